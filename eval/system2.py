"""System 2 on held-out episodes: the world model, the value's calibration against ground
truth, and how V ranks the first-step children.

    python -m eval.system2 --task plug --runs runs/sys2/plug-full-t05 runs/sys2/plug-tree \\
        --data seen=runs/data/plug unseen=runs/data/plug-unseen \\
        --truth seen=eval/results/truth_plug_seen.json unseen=eval/results/truth_plug_unseen.json

Held-out episodes: on the training set's dataset, the validation split of the run
(`training.split_episodes`, the same for every variant of one seed); on another dataset
(unseen configurations) every episode.

Metrics of one (run, dataset), each over the held-out D_sys2 rows named:
- next_node_exact: greedy n_k+1 given the history up to e_k (teacher forcing) has the
  same relation set as the recorded n_k+1, over successful transitions (the edge did not
  end in F; `<done>` rows excluded); a decoded node that does not parse counts as a miss.
- box_error_bins: mean |box coordinate difference| in quantisation bins over the
  objects of the same class in both nodes, over those transitions' parsed predictions.
- value_ece: expected calibration error (10 equal-width bins of V) of V(n_k) against
  the level-1 truth of the node under the collection's mix of continuations
  (`truth.node_truth`, P_mix), over every node whose recorded edges so far are its plan
  (segmentation recovered them); value_ece_best: the same against the best
  continuation's P_best (what an optimistic tau_e > 0.5 leans to); value_ece_outcomes:
  the same against the held-out episodes' own outcomes; value_ece_episode (with
  --episode-truth): against level 2, each held-out episode's own P_mix from the state it
  started from (`truth.episode_table`). V reads s0, the episode's first observation, and
  the nodes so far: level 1 averages over what s0 shows (object sizes, poses), level 2
  over how the edges so far went, so V can be sharper than either. Only a reference that
  conditions on all V reads has E[reference | V] = E[outcome | V]; the outcomes do, so
  value_ece_outcomes is the calibration proper, beside value_ece_outcomes_floor, what a
  calibrated V would score against as many outcomes (`ece_floor`); the truths say what a
  V that knew only the configuration and the prefix (level 1), or also the initial state
  (level 2), would read. value_ece_state (with --node-truth): against level 3, P_mix from
  each node's own state (`truth.node_table`), which conditions on all V reads and is the
  outcomes' calibration without their noise; beside it value_brier_state and
  truth_state_brier, V's and level 3's squared errors on the same nodes' outcomes (level
  3's is the lower if it knows at least what V does), value_reliability_state, the
  bins of V with the mean of level 3, level 1 and the outcomes in each, and
  truth_state_ece_mix, the value_ece that level 3 itself would score in V's place: what
  a V that knew each node's own success probability would lose against level 1 (it is
  estimated from n continuations per path, whose noise adds to it).
  value_ece_node_means: level 1 at its own resolution, the ECE of the mean V of each
  (configuration, prefix) against its P_mix (`grouped_calibration_error`): a calibrated
  V, however sharp, has E[V | configuration, prefix] = P_mix;
  value_ece_node_means_data (seen): the same for the training episodes' own success rate
  at each node, what learning the data's node means exactly would score. value_brier:
  mean (V - outcome)^2 over the same nodes, beside truth_brier, that of P_mix: a V lower
  than level 1's reads what decides outcomes beyond the configuration and the prefix, and
  so cannot match P_mix node by node (value_ece) however well calibrated it is.
- value_spearman: Spearman correlation, over (configuration, first edge) groups, between
  the mean V of the first-step children n_1 and their P_mix (value_spearman_best: P_best),
  pooled over the configurations; value_spearman_within: the same within each
  configuration, averaged (how the search ranks the children of one root, which the
  pooled rho can overstate: it also credits V for telling configurations apart).
  n_nodes_no_truth: nodes on their plan that the level-1 table has no truth for.
Tree and Chain train no value: their rows carry the world-model metrics only. They train
the same model (the same episodes and losses, `system2/variants.py`; they differ only in
the search), so a run of either gives both rows.

The result JSON (`eval/results/system2.json`) keeps one row per (family, split, variant,
tau_e, td_lambda, seed), seed being the run's training seed (which also draws its held-out
episodes; rows written before it was recorded count as seed 0); two runs of one call with
the same row are refused (one would hide the other); a run replaces its own
rows and keeps the others, written atomically with the provenance of every run that
contributed (commit, date, hardware, versions, command, training time and hardware of
each checkpoint, the digest of the data it trained on) and, in each row, of the
evaluation that made it and of the dataset it was measured on (`dataset_sha256`:
collections made with one seed on other hosts can differ in a few episodes). Each write
re-reads the file, so evaluations of other rows may share it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from eval.truth import load_or_make_episodes as episode_truth
from eval.truth import load_or_make_nodes as state_truth
from eval.truth import node_truth, read_table
from vinejax import checkpoint, io
from vinejax.data import datasets
from vinejax.envs import registry
from vinejax.scene import text
from vinejax.system2 import decode, losses, training, variants
from vinejax.system2 import model as M

REPO = Path(__file__).resolve().parent.parent
BATCH = 32  # rows per jitted model call
ECE_BINS = 10

# ----------------------------------------------------------------------------- metrics


def _bin_of(v: np.ndarray, bins: int) -> np.ndarray:
    """Each V's equal-width bin in [0, 1] (V = 1 in the last)."""
    return np.minimum((v * bins).astype(int), bins - 1)


def expected_calibration_error(v, p, bins: int = ECE_BINS) -> float:
    """sum_b (n_b / N) |mean V_b - mean p_b| over `bins` equal-width bins of V in [0, 1]
    (V = 1 falls in the last bin); v, p float[N] (p: the true probabilities)."""
    v, p = np.asarray(v, np.float64), np.asarray(p, np.float64)
    if v.shape != p.shape or v.ndim != 1 or len(v) == 0:
        raise ValueError(f"expected two equal non-empty 1-d arrays; got {v.shape} and {p.shape}")
    for name, x in (("values", v), ("references", p)):
        bad = x[~((x >= 0) & (x <= 1))]  # nan is bad too: its bin would be arbitrary
        if len(bad):
            raise ValueError(f"{len(bad)} {name} outside [0, 1] (the first: {bad[0]})")
    b = _bin_of(v, bins)
    total = 0.0
    for i in np.unique(b):
        hit = b == i
        total += hit.sum() * abs(v[hit].mean() - p[hit].mean())
    return float(total / len(v))


def grouped_calibration_error(v, p, groups, bins: int = ECE_BINS) -> float:
    """expected_calibration_error of each node's group mean of V against p, where a group
    is the nodes that share one truth (p equal within it: one configuration and prefix).

    A V that reads more than the truth conditions on (the scene graph of each node) need not
    match it node by node, but its mean over a group must: E[V | group] = E[outcome | group]
    = p (the tower rule), so this is V's calibration at the truth's own resolution."""
    v = np.asarray(v, np.float64)
    keys = {}
    index = np.array([keys.setdefault(g, len(keys)) for g in groups], np.int64)
    if index.shape != v.shape:
        raise ValueError(f"expected one group per value; got {index.shape} for {v.shape}")
    means = np.bincount(index, weights=v) / np.bincount(index)
    return expected_calibration_error(means[index], p, bins)


def data_node_means_error(groups, p, ref_groups, ref_success, bins: int = ECE_BINS):
    """(ECE against p of the success rate of the reference rows in each node's group, nodes
    scored): what a V that had learned exactly the training episodes' node means would score
    at level 1's resolution. Nodes whose group has no reference row are left out."""
    counts: dict = {}  # group -> (rows, successes)
    for g, s in zip(ref_groups, ref_success):
        n, wins = counts.get(g, (0, 0.0))
        counts[g] = (n + 1, wins + float(s))
    rate = np.array([counts[g][1] / counts[g][0] if g in counts else np.nan for g in groups])
    have = np.isfinite(rate)
    if not have.any():
        return float("nan"), 0
    return expected_calibration_error(rate[have], np.asarray(p)[have], bins), int(have.sum())


def ece_floor(v, draws: int = 200, seed: int = 0) -> float:
    """Mean ECE of V against outcomes drawn Bernoulli(V), independently per node: what a
    perfectly calibrated V scores against as many outcomes (a lower bound of the noise in
    value_ece_outcomes, whose nodes of one episode share its outcome)."""
    v = np.asarray(v, np.float64)
    rng = np.random.default_rng(seed)
    return float(
        np.mean([expected_calibration_error(v, rng.random(len(v)) < v) for _ in range(draws)])
    )


def reliability(v, references: dict, bins: int = ECE_BINS) -> list[dict]:
    """The reliability diagram of V: per non-empty equal-width bin of V (the bins of
    `expected_calibration_error`), its node count, mean V and the mean of each reference
    (references: {name: float[N]}, e.g. truths and outcomes of the same nodes)."""
    v = np.asarray(v, np.float64)
    b = _bin_of(v, bins)
    return [
        {
            "bin": [i / bins, (i + 1) / bins],
            "n": int((b == i).sum()),
            "v": float(v[b == i].mean()),
            **{
                name: float(np.asarray(r, np.float64)[b == i].mean())
                for name, r in references.items()
            },
        }
        for i in np.unique(b)
    ]


def ranks(x) -> np.ndarray:
    """1-based ranks of x, ties given their average rank."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(1, len(x) + 1)
    for value in np.unique(x):
        tie = x == value
        r[tie] = r[tie].mean()
    return r


def spearman(x, y) -> float:
    """Spearman's rank correlation (Pearson on average ranks); nan if either is constant."""
    rx, ry = ranks(x), ranks(y)
    if len(rx) != len(ry) or len(rx) < 2:
        raise ValueError(f"expected two equal arrays of >= 2 values; got {len(rx)} and {len(ry)}")
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = np.sqrt((rx**2).sum() * (ry**2).sum())
    return float((rx * ry).sum() / den) if den > 0 else float("nan")


def parse(tokens):
    """The SceneGraph of a node string, or None where it does not parse."""
    try:
        return text.parse_node(np.asarray(tokens))
    except ValueError:
        return None


def relation_set(graph) -> frozenset:
    """{(subject, predicate, object)} of a parsed (numpy) SceneGraph."""
    g = jax.tree.map(np.asarray, graph)
    return frozenset(
        (int(s), int(p), int(o))
        for s, p, o, ok in zip(g.rel_subject, g.rel_predicate, g.rel_object, g.rel_valid)
        if ok
    )


def box_errors(pred, true) -> list[float]:
    """Per object of a class in both graphs: mean |box coordinate difference| (bins)."""
    p, t = jax.tree.map(np.asarray, pred), jax.tree.map(np.asarray, true)
    boxes = lambda g: {int(c): g.obj_box[i] for i, c in enumerate(g.obj_class) if g.obj_valid[i]}
    bp, bt = boxes(p), boxes(t)
    return [float(np.abs(bp[c].astype(int) - bt[c].astype(int)).mean()) for c in bt if c in bp]


def compare_nodes(pred_tokens, true_tokens) -> tuple[bool, list[float]]:
    """(same relation set, per-object box errors) of a decoded node against the recorded
    one; an unparseable prediction is (False, [])."""
    pred, true = parse(pred_tokens), parse(true_tokens)
    if true is None:
        raise ValueError(f"a recorded node does not parse: {text.to_words(true_tokens)}")
    if pred is None:
        return False, []
    return relation_set(pred) == relation_set(true), box_errors(pred, true)


# ----------------------------------------------------------------------------- the model


def load_run(run_dir, seen: datasets.Dataset | None = None):
    """(TrainConfig, params, s0 statistics, metrics.json) of a training run directory.

    seen: the dataset the run is evaluated on as trained on; CheckpointError unless the run
    was trained on it (its shards and the episodes its split gives), as the checkpoint and
    metrics record it: otherwise the held-out episodes would not be the run's."""
    run_dir = Path(run_dir)
    path = run_dir / training.CHECKPOINT
    cfg = checkpoint.load_checkpoint(path).config
    if not isinstance(cfg, training.TrainConfig):
        raise checkpoint.CheckpointError(f"{path}: not a System 2 training checkpoint")
    digest = None if seen is None else training.data_digest(seen, cfg)
    state, stats = training.load(path, cfg, digest)
    metrics = json.loads((run_dir / training.METRICS).read_text())
    if digest is not None and metrics.get("data", digest) != digest:
        raise checkpoint.CheckpointError(
            f"{run_dir}: trained on {metrics.get('dataset')}, not on {seen.root} as it is now "
            "(other shards or episodes): its held-out episodes are not this split's"
        )
    return cfg, state.params, stats, metrics


def history_to_edge(batch: datasets.Sys2Batch, length: int) -> jax.Array:
    """int[B, length] compacted body n_0 e_0 ... n_k e_k of each row: what the world
    model reads to predict n_k+1."""
    node_len, e = batch.nodes.shape[-1], batch.edges.shape[-1]
    body = M.fixed_body(batch.nodes, batch.edges)
    cut = (batch.k * (node_len + e) + node_len + e)[:, None]
    body = jnp.where(jnp.arange(body.shape[1])[None] < cut, body, text.PAD)
    return M.compact(body, length)[0]


def _values(params, cfg: M.Config, stats, table, rows):
    batch = datasets.sys2_batch(table, rows)
    r = losses.training_rows(batch, cfg.max_len)
    heads = M.apply_model(
        params, cfg, batch.instruction, M.normalise_state(stats, batch.s0), r.body
    )
    return heads.value[jnp.arange(rows.shape[0]), r.node_end[:, 0]]


def _next_nodes(params, cfg: M.Config, stats, table, rows):
    batch = datasets.sys2_batch(table, rows)
    body = history_to_edge(batch, cfg.max_len)
    s0 = M.normalise_state(stats, batch.s0)
    return decode.decode_node(params, cfg, batch.instruction, s0, body).node


_values_jit = jax.jit(_values, static_argnames="cfg")
_next_nodes_jit = jax.jit(_next_nodes, static_argnames="cfg")


def _batched(fn, params, cfg: M.Config, stats, table, rows, buckets=(), batch: int = BATCH):
    """fn over table rows in fixed-size batches (the last of a bucket padded with repeats,
    dropped), in the input order. buckets: history-length bounds (`losses.history_lengths`);
    the rows of a bucket run with their histories compacted to its bound, as in
    bucketed training (a model's outputs do not depend on the row length it is given)."""
    rows = np.asarray(rows)
    bounds = tuple(buckets) or (cfg.max_len,)
    lengths = losses.history_lengths(table)[rows]
    which = np.minimum(np.searchsorted(np.asarray(bounds), lengths), len(bounds) - 1)
    out = [None] * len(rows)
    for b, bound in enumerate(bounds):
        members = np.nonzero(which == b)[0]
        at = dataclasses.replace(cfg, max_len=bound)
        for lo in range(0, len(members), batch):
            take = members[np.arange(lo, lo + batch) % len(members)]
            y = np.asarray(fn(params, at, stats, table, jnp.asarray(rows[take], jnp.int32)))
            for i, j in enumerate(take[: min(batch, len(members) - lo)]):
                out[j] = y[i]
    return np.stack(out) if out else np.zeros((0,))


def node_values(params, cfg: M.Config, stats, table, rows, buckets=(), batch=BATCH) -> np.ndarray:
    """float[n]: V(n_k | z, l, s0) of the table rows (int[n])."""
    return _batched(_values_jit, params, cfg, stats, table, rows, buckets, batch)


def next_nodes(params, cfg: M.Config, stats, table, rows, buckets=(), batch=BATCH) -> np.ndarray:
    """int[n, L]: the greedy next node of the table rows (int[n]), teacher-forced."""
    return _batched(_next_nodes_jit, params, cfg, stats, table, rows, buckets, batch)


# ----------------------------------------------------------------------------- ground truth of rows


def schedule_weights(ds: datasets.Dataset) -> dict:
    """{config name: {path name: share of the configuration's episodes}} of a dataset."""
    task = registry.get(ds.manifest["task"])
    paths = ds.manifest["info"]["paths"]
    ep = ds.episodes
    out: dict = {}
    for c, p in zip(ep.config_id, ep.path_id):
        per = out.setdefault(task.config_names[int(c)], {})
        per[paths[int(p)]] = per.get(paths[int(p)], 0) + 1
    return {c: {p: n / sum(per.values()) for p, n in per.items()} for c, per in out.items()}


def row_truth(
    ds: datasets.Dataset, table, truth: dict, weights: dict, own=None, states=None
) -> dict:
    """Per table row: its node's P_mix and P_best (nan where unknown), whether its recorded
    edges so far are its plan (aligned), k, and the (configuration, first edge) group.
    A `<done>` row is aligned only after the whole plan: a success whose segmentation
    missed an edge ends on the goal node, not on the plan prefix its edges match.
    own: level-2 tables of episodes (`truth.episode_table`); "own" is then each row's P_mix
    from its episode's own initial state (nan for episodes without one). states: a level-3
    table (`truth.node_table`); "state" is then each row's P_mix from its node's own state."""
    task = registry.get(ds.manifest["task"])
    ep = ds.episodes
    e, k = np.asarray(table.episode), np.asarray(table.k)
    mix, best = np.full(len(e), np.nan), np.full(len(e), np.nan)
    mine, at_state = np.full(len(e), np.nan), np.full(len(e), np.nan)
    aligned = np.zeros(len(e), bool)
    group, node = [], []
    for i, (ei, ki) in enumerate(zip(e, k)):
        plan, plan_len = ep.plan[ei], int(ep.plan_len[ei])
        config = task.config_names[int(ep.config_id[ei])]
        group.append((config, tuple(int(x) for x in plan[0])))
        node.append((config, plan[:ki].tobytes()))
        if ki > plan_len or not np.array_equal(ep.edge[ei, :ki], plan[:ki]):
            continue
        if ep.edge[ei, ki, 0] == text.DONE and ki != plan_len:
            continue
        aligned[i] = True
        prefix, w = plan[:ki].tolist(), weights.get(config, {})
        if config in truth:
            mix[i], best[i] = node_truth(truth[config], w, prefix)
        if own is not None and str(int(ei)) in own:
            mine[i] = node_truth(own[str(int(ei))], w, prefix)[0]
        if states is not None and f"{int(ei)}/{int(ki)}" in states:
            at_state[i] = node_truth(states[f"{int(ei)}/{int(ki)}"], w, ())[0]
    return {
        "mix": mix,
        "best": best,
        "own": mine,
        "state": at_state,
        "aligned": aligned,
        "k": k,
        "group": group,  # (configuration, first edge): the Spearman groups
        "node": node,  # (configuration, prefix): the nodes one level-1 truth covers
    }


# ----------------------------------------------------------------------------- one evaluation


def _children(v, truth, groups, keep) -> dict:
    """{configuration: {first edge: (mean V, truth)}} of the kept rows with a truth."""
    by: dict = {}
    for vi, ti, (config, edge), ok in zip(v, truth, groups, keep):
        if ok and np.isfinite(ti):
            by.setdefault(config, {}).setdefault(edge, ([], ti))[0].append(vi)
    return {c: {e: (np.mean(vs), t) for e, (vs, t) in kids.items()} for c, kids in by.items()}


def _grouped_spearman(v, truth, groups, keep) -> tuple[float, int]:
    """Spearman's rho of the first-step children of every configuration, pooled."""
    pairs = [pair for kids in _children(v, truth, groups, keep).values() for pair in kids.values()]
    if len(pairs) < 2:
        return float("nan"), len(pairs)
    return spearman(*zip(*pairs)), len(pairs)


def _spearman_within(v, truth, groups, keep) -> tuple[float, int]:
    """(Spearman's rho among one configuration's first-step children, averaged over the
    configurations weighted by their children; configurations counted). This is how the
    search ranks siblings under one root; the pooled rho also credits V for ranking one
    configuration above another. Configurations with one child, or whose children's
    truths (or values) are all equal, have no rho and are left out."""
    rhos, weights = [], []
    for kids in _children(v, truth, groups, keep).values():
        if len(kids) >= 2 and np.isfinite(rho := spearman(*zip(*kids.values()))):
            rhos.append(rho)
            weights.append(len(kids))
    return (float(np.average(rhos, weights=weights)) if rhos else float("nan")), len(rhos)


def _eval_buckets(cfg: training.TrainConfig, table) -> tuple[int, ...]:
    """The run's length buckets, the last widened to the longest row of the table."""
    longest = losses.history_len(table)
    if longest > cfg.model.max_len:
        raise ValueError(f"a held-out history of {longest} tokens exceeds the run's max_len")
    b = cfg.length_buckets
    return b if b and b[-1] >= longest else (*[x for x in b if x < longest], cfg.model.max_len)


def evaluate(
    params,
    cfg: training.TrainConfig,
    stats,
    ds,
    episodes,
    truth,
    weights,
    batch: int = BATCH,
    own_truth: dict | None = None,
    train_episodes=None,
    state_truth: dict | None = None,
) -> dict:
    """The metrics (module docstring) of one model on the given episodes of a dataset
    (batch: rows per model call; own_truth: level-2 tables of some of the episodes;
    state_truth: a level-3 table of some of their nodes;
    train_episodes: the run's training episodes of this dataset, for
    value_ece_node_means_data)."""
    table = datasets.sys2_table(ds, episodes)
    n_rows = int(table.episode.shape[0])
    rows = np.arange(n_rows)
    ep = ds.episodes
    e, k = np.asarray(table.episode), np.asarray(table.k)
    terminal = np.asarray(ep.terminal)[e, k]
    done = np.asarray(ep.edge)[e, k, 0] == text.DONE
    moved = rows[~terminal & ~done]  # successful transitions
    buckets = _eval_buckets(cfg, table)
    pred = next_nodes(params, cfg.model, stats, table, moved, buckets, batch)
    true = np.asarray(ep.node_tokens)[e[moved], np.asarray(ep.next_node)[e[moved], k[moved]]]
    exact, boxes, unparsed = [], [], 0
    for p, t in zip(pred, true):
        same, errors = compare_nodes(p, t)
        exact.append(same)
        boxes.extend(errors)
        unparsed += parse(p) is None
    out = {
        "next_node_exact": float(np.mean(exact)),
        "box_error_bins": float(np.mean(boxes)) if boxes else float("nan"),
        "n": int(len(episodes)),
        "n_transitions": int(len(moved)),
        "n_unparsed_nodes": int(unparsed),
        "n_boxes": len(boxes),
    }
    if variants.successful_only(cfg.variant):
        return {**out, "value_ece": None, "value_spearman": None}
    v = node_values(params, cfg.model, stats, table, rows, buckets, batch)
    t = row_truth(ds, table, truth, weights, own_truth, state_truth)
    known = np.isfinite(t["mix"])
    success = np.asarray(ep.success, np.float64)[e]  # each row's episode outcome
    first = known & (t["k"] == 1)
    rho, groups = _grouped_spearman(v, t["mix"], t["group"], first)
    rho_best, _ = _grouped_spearman(v, t["best"], t["group"], first)
    rho_within, configs = _spearman_within(v, t["mix"], t["group"], first)
    keep_best = np.isfinite(t["best"])
    own = known & np.isfinite(t["own"])
    simulated = {}
    if own.any():
        simulated = {
            "value_ece_episode": expected_calibration_error(v[own], t["own"][own]),
            "n_nodes_episode": int(own.sum()),
            "truth_episode_mean": float(t["own"][own].mean()),
        }
    at = known & np.isfinite(t["state"])
    if at.any():
        simulated |= {
            "value_ece_state": expected_calibration_error(v[at], t["state"][at]),
            "n_nodes_state": int(at.sum()),
            "truth_state_mean": float(t["state"][at].mean()),
            "value_brier_state": float(np.mean(np.square(v[at] - success[at]))),
            "truth_state_brier": float(np.mean(np.square(t["state"][at] - success[at]))),
            "truth_state_ece_mix": expected_calibration_error(t["state"][at], t["mix"][at]),
            "value_reliability_state": reliability(
                v[at], {"state": t["state"][at], "mix": t["mix"][at], "outcome": success[at]}
            ),
        }
    data = {}
    if train_episodes is not None:
        ref_table = datasets.sys2_table(ds, np.asarray(train_episodes))
        ref = row_truth(ds, ref_table, {}, weights)
        ref_success = np.asarray(ep.success, np.float64)[np.asarray(ref_table.episode)]
        err, scored = data_node_means_error(
            [g for g, ok in zip(t["node"], known) if ok],
            t["mix"][known],
            [g for g, ok in zip(ref["node"], ref["aligned"]) if ok],
            ref_success[ref["aligned"]],
        )
        data = {"value_ece_node_means_data": err, "n_nodes_data": scored}
    return {
        **out,
        "value_ece": expected_calibration_error(v[known], t["mix"][known]),
        "value_ece_node_means": grouped_calibration_error(
            v[known], t["mix"][known], [g for g, ok in zip(t["node"], known) if ok]
        ),
        "value_ece_best": expected_calibration_error(v[keep_best], t["best"][keep_best]),
        "value_ece_outcomes": expected_calibration_error(v[known], success[known]),
        "value_ece_outcomes_floor": ece_floor(v[known]),
        "value_brier": float(np.mean(np.square(v[known] - success[known]))),
        "truth_brier": float(np.mean(np.square(t["mix"][known] - success[known]))),
        "value_spearman": rho,
        "value_spearman_best": rho_best,
        "value_spearman_within": rho_within,
        "n_nodes": int(known.sum()),
        "n_nodes_unaligned": int((~t["aligned"]).sum()),
        "n_nodes_no_truth": int((t["aligned"] & ~known).sum()),
        "n_spearman_groups": groups,
        "n_spearman_configs": configs,
        "v_mean": float(v[known].mean()),
        "truth_mean": float(t["mix"][known].mean()),
        **simulated,
        **data,
    }


# ----------------------------------------------------------------------------- main


def _pairs(items: list[str], flag: str) -> dict:
    out = {}
    for item in items:
        split, sep, path = item.partition("=")
        if not sep or split not in ("seen", "unseen"):
            raise SystemExit(f"{flag} {item!r}: expected seen=PATH or unseen=PATH")
        out[split] = path
    return out


def dataset_digest(ds: datasets.Dataset) -> str:
    """sha256 of a dataset's shard hashes: which collection a row was measured on."""
    return io.sha256(" ".join(ds.shard_hashes).encode())


def _run_facts(run_dir, cfg, metrics) -> dict:
    return {
        "run": str(run_dir),
        "variant": cfg.variant,
        "tau_e": cfg.loss.tau,
        "td_lambda": cfg.loss.td_lambda,
        "ema": cfg.loss.ema,
        "steps": cfg.steps,
        "batch_size": cfg.batch_size,
        "model": {"d_model": cfg.model.d_model, "n_layers": cfg.model.n_layers},
        "train_time_s": metrics.get("train_time_s"),
        "train_device": metrics.get("device"),
        "train_host_cpus": metrics.get("host_cpus"),
        "dataset": metrics.get("dataset"),
        "data": metrics.get("data"),  # training's digest of its shards and split
        "rows": metrics.get("rows"),
    }


def main(argv=None) -> int:
    from vinejax import runtime

    sys.path.insert(0, str(REPO / "bench"))
    from common import run_info, write_result

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", choices=registry.names(), required=True)
    ap.add_argument("--runs", nargs="+", required=True, help="training run directories")
    ap.add_argument("--data", nargs="+", required=True, help="seen=DIR [unseen=DIR]")
    ap.add_argument("--truth", nargs="+", required=True, help="seen=JSON [unseen=JSON]")
    ap.add_argument("--out", default=str(REPO / "eval/results/system2.json"))
    ap.add_argument("--batch", type=int, default=BATCH, help="rows per model call")
    ap.add_argument(
        "--episode-truth",
        nargs="+",
        default=[],
        help="seen=JSON [unseen=JSON]: level-2 tables of the held-out episodes (made there "
        "if absent or made for other episodes; minutes of simulation)",
    )
    ap.add_argument("--episode-n", type=int, default=8, help="level 2: operators per path")
    ap.add_argument(
        "--node-truth",
        nargs="+",
        default=[],
        help="seen=JSON [unseen=JSON]: level-3 tables of the held-out episodes' nodes (made "
        "there if absent or made for other episodes; more simulation than level 2)",
    )
    ap.add_argument("--node-n", type=int, default=8, help="level 3: operators per path")
    ap.add_argument(
        "--episode-max",
        type=int,
        default=0,
        help="levels 2 and 3 of the first N held-out episodes only",
    )
    args = ap.parse_args(argv)
    # every core for the model, unless levels 2 or 3 simulate (pinned as collection is)
    simulates = args.episode_truth or args.node_truth
    runtime.configure(pin_cpu=None if simulates else False)
    data, truth_files = _pairs(args.data, "--data"), _pairs(args.truth, "--truth")
    own_files = _pairs(args.episode_truth, "--episode-truth")
    node_files = _pairs(args.node_truth, "--node-truth")
    for flag, n in (("--episode-n", args.episode_n), ("--node-n", args.node_n)):
        if n < 1:
            raise SystemExit(f"{flag} {n}: expected 1 or more operators per path")
    if args.episode_max < 0:
        raise SystemExit(f"--episode-max {args.episode_max}: expected 0 (all) or more episodes")
    if "seen" not in data:
        raise SystemExit("--data needs seen=DIR (the dataset the runs were trained on)")
    out = Path(args.out)
    info = run_info()
    evaluated = {"date": info["date"], "commit": info["git"]["commit"], "argv": info["argv"]}
    rows, runs = [], []  # this call's, merged into the file at each write
    sets = {s: datasets.load(d) for s, d in data.items()}
    # levels 2 and 3 simulate with the engine that collected each set (one per split)
    sims = {
        s: registry.get(args.task).make_params(engine=ds.manifest["info"]["engine"])
        for s, ds in sets.items()
        if s in own_files or s in node_files
    }
    missing = sorted(set(sets) - set(truth_files))
    if missing:  # before any model work: a row without truth would fail after it
        raise SystemExit(f"--truth has no table for {', '.join(missing)} (--data has)")
    try:
        truths = {
            s: read_table(f, args.task, sets[s].manifest["info"]["engine"])
            for s, f in truth_files.items()
            if s in sets
        }
    except ValueError as e:
        raise SystemExit(f"--truth {e}") from None
    for run_dir in args.runs:
        cfg, params, stats, metrics = load_run(run_dir, sets["seen"])
        facts = _run_facts(run_dir, cfg, metrics)
        for split, ds in sets.items():
            if ds.manifest["task"] != args.task:
                raise SystemExit(
                    f"--data {split}: a {ds.manifest['task']} dataset, not {args.task}"
                )
            if split == "seen":
                trained, episodes = training.split_episodes(ds, cfg)
            else:  # another dataset: every episode held out, none trained on
                trained, episodes = None, np.arange(len(ds))
            own = at_nodes = None
            some = episodes[: args.episode_max or None]
            if split in own_files:
                own = episode_truth(own_files[split], ds, some, sims[split], args.episode_n)
            if split in node_files:
                at_nodes = state_truth(node_files[split], ds, some, sims[split], args.node_n)
            m = evaluate(
                params,
                cfg,
                stats,
                ds,
                episodes,
                truths[split],
                schedule_weights(ds),
                args.batch,
                own,
                trained,
                at_nodes,
            )
            shared = ("Tree", "Chain") if variants.successful_only(cfg.variant) else ("Full",)
            for variant in shared:
                row = {
                    "family": args.task,
                    "split": split,
                    "variant": variant,
                    "tau_e": None if variant != "Full" else cfg.loss.tau,
                    "seed": cfg.seed,
                    **m,
                    "td_lambda": facts["td_lambda"],
                    "gamma": cfg.loss.gamma,
                    "train_time_s": facts["train_time_s"],
                    "train_hardware": f"{facts['train_device']}, {facts['train_host_cpus']} host CPUs",
                    "run": str(run_dir),
                    "dataset": str(ds.root),
                    "dataset_sha256": dataset_digest(ds),
                    "truth": truth_files.get(split),
                    "evaluated": evaluated,
                }
                shown = {
                    k: row[k]
                    for k in row
                    if k not in ("run", "dataset", "dataset_sha256", "truth", "evaluated")
                }
                print(json.dumps(shown))
                twin = [r["run"] for r in rows if _row_id(r) == _row_id(row)]
                if twin and twin[0] != row["run"]:
                    raise SystemExit(
                        f"{run_dir} and {twin[0]} give the same row {_row_id(row)}: "
                        "evaluate them in separate result files (--out)"
                    )
                rows = [r for r in rows if _row_id(r) != _row_id(row)] + [row]
        runs = [r for r in runs if r["run"] != str(run_dir)] + [facts]
        write_result(out, _merged(out, info, rows, runs))
    write_result(out, _merged(out, info, rows, runs), complete=True)
    print(f"wrote {out}")
    return 0


def _row_id(row: dict) -> tuple:
    named = ("family", "split", "variant", "tau_e", "td_lambda")
    return tuple(row.get(f) for f in named) + (row.get("seed", 0),)


def _merged(out: Path, info: dict, rows: list, runs: list) -> dict:
    """The result file as it is now (another evaluation may have written it since this one
    started) with this call's rows and runs in place of theirs, and this call's provenance;
    fields of earlier calls are kept (each row says which evaluation made it)."""
    old = json.loads(out.read_text()) if out.exists() else {}
    mine = {_row_id(r) for r in rows}
    names = {r["run"] for r in runs}
    return {
        **old,
        **info,
        "rows": [r for r in old.get("rows", []) if _row_id(r) not in mine] + rows,
        "runs": [r for r in old.get("runs", []) if r["run"] not in names] + runs,
    }


if __name__ == "__main__":
    sys.exit(main())
