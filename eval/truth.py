"""Ground truth for the System 2 evaluation: cached tables of per-path outcomes, and the
success probability of a node from them.

Level 1 (`vinejax.data.ground_truth.continuations`) simulates every continuation of a
(configuration, prefix) from fresh episodes, so the continuations of any prefix are a
subset of those of the empty prefix: one call per configuration, with prefix (), gives
every (configuration, prefix) of that configuration. Each path's Rate also counts the
episodes alive at each node (`Rate.reached`), so

    P(success | configuration c, prefix z_k, alive at node k, path pi) = s_pi / reached_pi[k]

and a node whose continuation is not yet chosen is a mixture over the paths that begin
with its prefix. Under the demonstrations' own mix of continuations (what tau_e = 0.5
estimates, `losses.py`), path pi is continued in proportion to its share w_pi of the
collection's schedule for c and to the chance of being alive at node k:

    P_mix(c, z_k) = sum_pi w_pi s_pi / n_pi  /  sum_pi w_pi reached_pi[k] / n_pi

and the best continuation's is P_best(c, z_k) = max_pi s_pi / reached_pi[k].

The table (`truth_table`) is a JSON file: per configuration, per path, its plan and Rate,
with provenance; `load_or_make` reuses a file made with the same family, configurations,
n, seed and engine by the same simulation code (`simulation_digest`).

Level 2 of held-out episodes (`episode_table`): the same per-path Rates, but from the
state each episode started from (its placement and hidden variation, reproduced from the
collection's seed), so its P_mix conditions on everything s0 can show, which level 1
averages over (object sizes, poses). It still averages over how the edges so far went,
which V reads in the nodes: a V sharper than either truth is not miscalibrated for it
(`eval.system2`, value_ece_outcomes).

Level 3 of the nodes of held-out episodes (`node_table`): each episode replayed to the
node (its collection's own steps, checked against the stored frames), then continued n
times from there by its own operator (phase, pace, the held object as it measured it),
the noise of every later edge drawn afresh, along each path that agrees with the episode
so far, mixed by the schedule's shares. It conditions on everything the node's history
can show, so E[level 3 | V] = E[outcome | V] for any V that reads the nodes: the
calibration of such a V against it is that against the outcomes, without their noise.
Continuing an episode along another path that agrees with it so far gives an episode of
that path: the operator reads only the edge it is on, so such paths were executed alike.
"""

from __future__ import annotations

import ast
import dataclasses
import datetime
import functools
import hashlib
import inspect
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import io
from vinejax.data import collect, datasets, ground_truth, pipeline
from vinejax.data import operators as ops
from vinejax.envs import base, registry

SCHEMA = 1


def _commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=20,
            cwd=Path(__file__).resolve().parent,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def truth_table(task, params, configs, n: int, seed: int = 0, progress=sys.stderr) -> dict:
    """{"configs": {config: {path: {"plan": [[verb, object, target], ...], **Rate}}}, ...}:
    n fresh episodes of every path of each configuration (level 1, prefix ())."""
    task = registry.get(task)
    table = {}
    for i, name in enumerate(configs):
        record = task.config(name)
        plans = {
            p: np.asarray(plan)[:plan_len].tolist() for p, (plan, plan_len) in task.paths(record)
        }
        key = jax.random.fold_in(jax.random.key(seed), i)
        rates = ground_truth.continuations(task, params, name, (), n=n, key=key)
        table[name] = {r.path: {"plan": plans[r.path], **dataclasses.asdict(r)} for r in rates}
        if progress is not None:
            rows = ", ".join(f"{r.path} {r.successes}/{r.n}" for r in rates)
            progress.write(f"truth {task.name} {name}: {rows}\n")
            progress.flush()
    return table


# What decides an episode's outcome: the environments (MJCF, hidden variation, predicates),
# the operators and the rollout. Paths are relative to the vinejax package.
SIMULATION_SOURCES = ("envs", "data/operators.py", "data/collect.py", "data/ground_truth.py")


def simulation_digest() -> str:
    """sha256 of the simulation's code (`SIMULATION_SOURCES`), so a table made by other
    physics or operators is remade rather than reused. What is hashed is each file's syntax
    tree without docstrings (`_code`): comments, docstrings and layout do not count."""
    root = Path(registry.__file__).resolve().parent.parent
    files = []
    for name in SIMULATION_SOURCES:
        path = root / name
        files += sorted(path.rglob("*.py")) if path.is_dir() else [path]
    h = hashlib.sha256()
    for f in files:
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + _code(f.read_text()) + b"\0")
    return h.hexdigest()


def _code(source: str) -> bytes:
    """The syntax tree of Python source, docstrings left out, as bytes."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, annotate_fields=False).encode()


def _key(task, params, configs, n: int, seed: int) -> dict:
    return {
        "schema": SCHEMA,
        "family": registry.get(task).name,
        "configs": list(configs),
        "n": n,
        "seed": seed,
        "engine": params.engine,
        "simulation": simulation_digest(),
    }


def _cached(path, key: dict, field: str, make, progress) -> dict:
    """The `field` of the JSON file at `path` if it was made for `key`; otherwise make()'s
    result, written there atomically with its key and provenance."""
    path = Path(path)
    if path.exists():
        old = json.loads(path.read_text())
        if old.get("key") == key:
            return old[field]
        if progress is not None:
            progress.write(
                f"{path}: made for another {_key_change(old.get('key'), key)}; remaking\n"
            )
    t = datetime.datetime.now(datetime.UTC)
    made = make()
    io.atomic_write_json(
        path,
        {
            "key": key,
            "commit": _commit(),
            "date": t.isoformat(timespec="seconds"),
            "seconds": (datetime.datetime.now(datetime.UTC) - t).total_seconds(),
            "argv": sys.argv,
            field: made,
        },
    )
    return made


def _key_change(old, new: dict) -> str:
    """The fields in which a table's key differs from the one wanted, as JSON, long values
    (digests, lists of shards) cut short: e.g.
    'simulation ("e185ac3200720c91d724... -> "9c1b4ab7e185ac320072...)'."""
    if not isinstance(old, dict):
        return f"key ({old!r})"
    short = lambda v: s if len(s := json.dumps(v)) <= 24 else s[:21] + "..."
    changed = [
        f"{name} ({short(old.get(name))} -> {short(new.get(name))})"
        for name in sorted(set(old) | set(new))
        if old.get(name) != new.get(name)
    ]
    return ", ".join(changed)


def read_table(path, family: str, engine: str) -> dict:
    """The `configs` of a level-1 table (`load_or_make`) made for `family` and `engine` by
    this checkout's simulation code; ValueError naming the file and what differs otherwise
    (a table of other physics would score V against outcomes that no longer happen)."""
    table = json.loads(Path(path).read_text())
    key, want = table.get("key"), {"family": family, "engine": engine}
    want["simulation"] = simulation_digest()
    if not isinstance(key, dict) or any(key.get(k) != v for k, v in want.items()):
        old = {k: key.get(k) for k in want} if isinstance(key, dict) else key
        raise ValueError(f"{path}: a table made for another {_key_change(old, want)}; remake it")
    return table["configs"]


def load_or_make(path, task, params, configs, n: int, seed: int = 0, progress=sys.stderr) -> dict:
    """The truth table of `path` if it was made for the same (family, configs, n, seed,
    engine, simulation code); otherwise made afresh (`truth_table`) and written there atomically."""
    key = _key(task, params, configs, n, seed)
    make = lambda: truth_table(task, params, configs, n, seed, progress)
    return _cached(path, key, "configs", make, progress)


# ----------------------------------------------------------------------------- node truth


def _begins(plan, prefix) -> bool:
    return len(plan) >= len(prefix) and all(
        tuple(a) == tuple(b) for a, b in zip(plan, prefix, strict=False)
    )


def node_truth(paths: dict, weights: dict, prefix) -> tuple[float, float]:
    """(P_mix, P_best) of a node of one configuration (module docstring).

    paths: the configuration's entry of a truth table ({path: {"plan", "n", "successes",
    "reached"}}); weights: {path: share of the collection's schedule} (missing: 0);
    prefix: the (verb, object, target) edges done. nan where no path begins with the
    prefix or no episode of it was alive at the node.
    """
    k = len(prefix)
    num = den = 0.0
    best = float("nan")
    for name, r in paths.items():
        if not _begins(r["plan"], prefix) or r["n"] == 0:
            continue
        alive = r["reached"][k]
        w = weights.get(name, 0.0)
        num += w * r["successes"] / r["n"]
        den += w * alive / r["n"]
        if alive:
            p = r["successes"] / alive
            best = p if np.isnan(best) else max(best, p)
    return (num / den if den > 0 else float("nan")), best


# ----------------------------------------------------------------------------- level 2 of episodes


def initial_states(ds, episodes, params) -> base.EnvState:
    """The states the dataset's episodes (indices) started from, hidden variation included,
    reproduced from its manifest's seed and batch size (`pipeline.episode_keys`). ValueError
    naming the first episode whose first observation is not the stored one (a set collected
    by other code or appended to with another seed)."""
    task = registry.get(ds.manifest["task"])
    info = ds.manifest["info"]
    episodes = np.asarray(episodes)
    keys = pipeline.episode_keys(jax.random.key(info["seed"]), info["batch_size"], episodes)
    configs = jnp.asarray(ds.episodes.config_id[episodes])
    reset = jax.jit(jax.vmap(lambda k, c: collect.reset_of(task, params, k, c)))
    states = reset(keys, configs)
    stored = ds.frames.obs[datasets.frame_start(ds.record)[episodes]]
    off = ~np.isclose(np.asarray(states.obs), stored, atol=1e-4).all(-1)
    if off.any():
        raise ValueError(
            f"{ds.root}: episode {int(episodes[off][0])} does not start where its collection "
            f"(seed {info['seed']}, batch {info['batch_size']}) resets to"
        )
    return states


def episode_table(ds, episodes, params, n: int, seed: int = 0, progress=sys.stderr) -> dict:
    """{episode: {path: {"plan", **Rate}}}: level 2 of each episode (indices into ds), n
    fresh operators along every path of its configuration from the state it started from
    (its own hidden variation and placement), noise from fold_in(key(seed), episode), so an
    episode's entry does not depend on which others are asked for. The entry of an episode
    reads as a configuration's entry of a truth table (`node_truth`)."""
    task = registry.get(ds.manifest["task"])
    episodes = np.asarray(episodes)
    states = initial_states(ds, episodes, params)
    key = jax.random.key(seed)
    paths = []  # per episode: (names, plans [P, K, 3], plan_lens [P]) of its configuration
    for c in ds.episodes.config_id[episodes]:
        names, plans = zip(*task.paths(task.config(task.config_names[int(c)])))
        paths.append((names, *(np.stack([np.asarray(x[i]) for x in plans]) for i in (0, 1))))
    table = {}
    # one batched simulation per number of paths (configurations of a family may differ)
    for n_paths in sorted({len(names) for names, _, _ in paths}):
        mine = np.array([i for i, p in enumerate(paths) if len(p[0]) == n_paths])
        rates = ground_truth.from_states(
            task,
            params,
            jax.tree.map(lambda a, mine=mine: a[mine], states),
            np.stack([paths[i][1] for i in mine]),
            np.stack([paths[i][2] for i in mine]),
            n,
            jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(episodes[mine])),
        )
        for i, per_path in zip(mine, rates):
            names, plan, plan_len = paths[i]
            table[str(int(episodes[i]))] = {
                name: {"plan": plan[p][: plan_len[p]].tolist(), **dataclasses.asdict(r)}
                for p, (name, r) in enumerate(zip(names, per_path))
            }
        if progress is not None:
            progress.write(f"episode truth {task.name}: {len(table)}/{len(episodes)} episodes\n")
            progress.flush()
    return table


def _episodes_key(ds, episodes, params, n: int, seed: int) -> dict:
    """What a table of some of a dataset's episodes is made from."""
    return {
        "schema": SCHEMA,
        "family": ds.manifest["task"],
        "dataset": ds.shard_hashes,
        "episodes": hashlib.sha256(np.asarray(episodes, np.int64).tobytes()).hexdigest(),
        "n": n,
        "seed": seed,
        "engine": params.engine,
        "simulation": simulation_digest(),
    }


def load_or_make_episodes(path, ds, episodes, params, n: int, seed: int = 0, progress=sys.stderr):
    """`episode_table` of `path` if made for the same dataset (its shards' hashes),
    episodes, n, seed, engine and simulation code; otherwise made and written there."""
    key = _episodes_key(ds, episodes, params, n, seed)
    make = lambda: episode_table(ds, episodes, params, n, seed, progress)
    return _cached(path, key, "episodes", make, progress)


# ----------------------------------------------------------------------------- level 3 of nodes


@functools.partial(jax.jit, static_argnames="task")
def _states_at(task, params, keys, config_ids, profiles, plans, plan_lens, steps):
    """(state, operator) [B, M] of the episodes `collect.rollout` runs from these inputs, as
    they were before the action of control step steps[b, m]: the collection's own steps
    (`collect._start`, `collect._tick`), so the episodes are the stored ones."""
    state, op = jax.vmap(functools.partial(collect._start, task, params))(
        keys, config_ids, profiles, plans, plan_lens
    )
    tick = jax.vmap(functools.partial(collect._tick, task, params))
    snap = jax.tree.map(lambda x: jnp.repeat(x[:, None], steps.shape[1], axis=1), (state, op))

    def body(t, carry):
        state, op, snap = carry
        hit = steps == t
        snap = jax.tree.map(
            lambda s, x: jnp.where(hit.reshape(hit.shape + (1,) * (x.ndim - 1)), x[:, None], s),
            snap,
            (state, op),
        )
        state, op, _ = tick(state, op)
        return state, op, snap

    return jax.lax.fori_loop(0, jnp.max(steps) + 1, body, (state, op, snap))[2]


def scored_nodes(ds, episodes) -> np.ndarray:
    """bool[E, M]: the nodes k < n_tuples of the episodes (indices) whose recorded edges so
    far are the plan, the nodes `eval.system2` scores (M: the most tuples of any)."""
    ep = ds.episodes
    episodes = np.asarray(episodes)
    m = int(ep.n_tuples[episodes].max())
    keep = np.zeros((len(episodes), m), bool)
    for i, e in enumerate(episodes):
        for k in range(min(int(ep.n_tuples[e]), int(ep.plan_len[e]) + 1)):
            keep[i, k] = np.array_equal(ep.edge[e, :k], ep.plan[e, :k])
    return keep


def node_states(ds, episodes, params, batch: int = 128):
    """(episode [N], k [N], state [N], operator [N]) at every scored node (`scored_nodes`) of
    the dataset's episodes (indices) where its episode is not over: each episode replayed
    from its collection's seed and batch size (`pipeline.episode_keys`) to the frame of the
    node, operator included. ValueError naming the first episode whose replay leaves its
    stored frames (a set collected by other code, or appended to with another seed)."""
    task = registry.get(ds.manifest["task"])
    info, ep = ds.manifest["info"], ds.episodes
    episodes = np.asarray(episodes)
    scored = scored_nodes(ds, episodes)
    frames = ep.node_frame[episodes, : scored.shape[1]]
    keep = scored & (frames < ep.length[episodes, None])
    steps = np.where(keep, frames, 0).astype(np.int32)
    first = datasets.frame_start(ds.record)[episodes]
    key = jax.random.key(info["seed"])
    parts = []
    for lo in range(0, len(episodes), batch):  # fixed-size batches: one compiled replay
        idx = np.arange(lo, lo + batch) % len(episodes)
        e = episodes[idx]
        state, op = _states_at(
            task,
            params,
            pipeline.episode_keys(key, info["batch_size"], e),
            jnp.asarray(ep.config_id[e]),
            ops.profile_batch(jnp.asarray(ep.profile_id[e])),
            jnp.asarray(ep.plan[e]),
            jnp.asarray(ep.plan_len[e]),
            jnp.asarray(steps[idx]),
        )
        n = min(batch, len(episodes) - lo)
        parts.append(jax.tree.map(lambda x, n=n: x[:n], (state, op)))
    state, op = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    stored = ds.frames.obs[first[:, None] + steps]
    off = keep & ~np.isclose(np.asarray(state.obs), stored, atol=1e-4).all(-1)
    if off.any():
        i, k = np.argwhere(off)[0]
        raise ValueError(
            f"{ds.root}: episode {int(episodes[i])} replayed from its collection (seed "
            f"{info['seed']}, batch {info['batch_size']}) leaves its stored frames by node {k}"
        )
    b, k = np.nonzero(keep & ~np.asarray(state.done))
    state, op = jax.tree.map(lambda x: x[b, k], (state, op))
    return episodes[b], k, state, op


def _continued(params, state, op, key, plan, plan_len):
    """(state, operator): one episode goes on from here with its own operator (its phase,
    pace, what it measured of a held object and the running edge's noise) along `plan`,
    which agrees with its own up to that edge, every later edge's noise drawn from `key`."""
    op = dataclasses.replace(op, plan=plan, plan_len=plan_len, noise_key=key)
    limit = jnp.minimum(ops.step_limit(op, params.sim.ctrl_dt), params.max_steps)
    return dataclasses.replace(state, info={**state.info, "step_limit": limit}), op


_continue = jax.jit(jax.vmap(_continued, in_axes=(None, 0, 0, 0, 0, 0)))


def _continuation_rates(task, params, state, op, plans, plan_lens, n, keys, batch=256):
    """[N][P] Rates of n continuations (`_continued`) of each of N episodes along each of
    its P plans (plans [N, P, K, 3], plan_lens [N, P]); episode i's noise from keys[i]."""
    e, p = plan_lens.shape
    total = e * p * n
    job = np.arange(total)
    source, path = job // (p * n), (job // n) % p
    job_keys = jax.vmap(lambda k: jax.random.split(k, p * n))(keys).reshape(total)
    size = min(batch, total)
    outs = []
    for lo in range(0, total, size):
        idx = np.arange(lo, lo + size) % total  # the last batch padded, the repeats dropped
        s, o = _continue(
            params,
            *jax.tree.map(lambda a, take=source[idx]: a[take], (state, op)),
            job_keys[idx],
            jnp.asarray(plans[source[idx], path[idx]]),
            jnp.asarray(plan_lens[source[idx], path[idx]]),
        )
        out, _ = collect.simulate(task, params, s, o, params.max_steps)
        keep = min(size, total - lo)
        outs.append([np.asarray(x)[:keep] for x in (out.success, out.cause, out.edges_done)])
    success, cause, edges = map(np.concatenate, zip(*outs))
    names, causes = tuple(str(i) for i in range(p)), base.failure_causes(task)
    return [
        ground_truth._rates(names, path[m], success[m], cause[m], causes, edges[m], plan_lens[i])
        for i, m in ((i, source == i) for i in range(e))
    ]


def _outcome_entry(ds, e: int) -> dict:
    """The level-3 entry of a node where episode e is over: its outcome, one episode of its
    path (nothing is left to simulate)."""
    ep = ds.episodes
    one = lambda x: np.asarray(x)[[e]]
    path = ds.manifest["info"]["paths"][int(ep.path_id[e])]
    task = registry.get(ds.manifest["task"])
    (rate,) = ground_truth._rates(
        (path,),
        np.zeros(1, int),
        one(ep.success),
        one(ep.cause),
        base.failure_causes(task),
        one(ep.plan_len),
        [int(ep.plan_len[e])],
    )
    return {path: {"plan": ep.plan[e, : ep.plan_len[e]].tolist(), **dataclasses.asdict(rate)}}


def node_table(ds, episodes, params, n: int, seed: int = 0, progress=sys.stderr) -> dict:
    """{"EPISODE/K": {path: {"plan", **Rate}}}: level 3 of each scored node of the episodes
    (indices into ds): n continuations from the node's own state (`node_states`) with the
    episode's own operator, noise of every later edge from fold_in(fold_in(key(seed),
    episode), k), along each path of its configuration that agrees with the episode's plan
    up to the node and the edge its operator has begun; where the episode is over (a success's
    `<done>` node), its outcome (`_outcome_entry`). An entry reads as a truth table's with
    the empty prefix (`node_truth(entry, w, ())`: every continuation starts alive)."""
    task = registry.get(ds.manifest["task"])
    ep = ds.episodes
    episodes = np.asarray(episodes)
    episode, k, state, op = node_states(ds, episodes, params)
    live = set(zip(episode.tolist(), k.tolist()))
    table = {
        f"{e}/{ki}": _outcome_entry(ds, e)
        for e, ki in (
            (int(episodes[i]), int(ki)) for i, ki in zip(*np.nonzero(scored_nodes(ds, episodes)))
        )
        if (e, ki) not in live
    }
    key = jax.random.key(seed)
    conts = []  # per live node: (names, plans [P, K, 3], plan_lens [P]) of its continuations
    begun = np.asarray(op.edge) + ((np.asarray(op.phase) > 0) | (np.asarray(op.t) > 0))
    for e, ki, edges in zip(episode, k, begun):
        own, own_len = ep.plan[e], int(ep.plan_len[e])
        upto = max(int(ki), min(int(edges), own_len))  # the edges it is committed to
        names, plans = zip(*task.paths(task.config(task.config_names[int(ep.config_id[e])])))
        keep = [
            (name, np.asarray(plan), int(plan_len))
            for name, (plan, plan_len) in zip(names, plans)
            if plan_len >= upto and np.array_equal(np.asarray(plan)[:upto], own[:upto])
        ]
        conts.append(tuple(zip(*keep)))
    for n_paths in sorted({len(c[0]) for c in conts}):  # one batched simulation per count
        mine = np.array([i for i, c in enumerate(conts) if len(c[0]) == n_paths])
        rates = _continuation_rates(
            task,
            params,
            *jax.tree.map(lambda a, mine=mine: a[mine], (state, op)),
            np.stack([np.stack(conts[i][1]) for i in mine]),
            np.array([conts[i][2] for i in mine], np.int32),
            n,
            jnp.stack(
                [jax.random.fold_in(jax.random.fold_in(key, episode[i]), k[i]) for i in mine]
            ),
        )
        for i, per_path in zip(mine, rates):
            names, plans, plan_lens = conts[i]
            table[f"{int(episode[i])}/{int(k[i])}"] = {
                name: {"plan": plans[j][: plan_lens[j]].tolist(), **dataclasses.asdict(r)}
                for j, (name, r) in enumerate(zip(names, per_path))
            }
        if progress is not None:
            progress.write(f"node truth {task.name}: {len(table)} nodes\n")
            progress.flush()
    return table


# what makes a level-3 table besides the simulation (`simulation_digest`)
_LEVEL_3 = (
    _states_at,
    scored_nodes,
    node_states,
    _continued,
    _continuation_rates,
    _outcome_entry,
    node_table,
)


def _level_3_digest() -> str:
    """sha256 of the syntax trees (`_code`) of the functions that make a level-3 table, so
    an edit elsewhere in this module leaves the tables as they are."""
    h = hashlib.sha256()
    for f in _LEVEL_3:
        h.update(_code(inspect.getsource(inspect.unwrap(f))) + b"\0")
    return h.hexdigest()


def load_or_make_nodes(path, ds, episodes, params, n: int, seed: int = 0, progress=sys.stderr):
    """`node_table` of `path` if made for the same dataset, episodes, n, seed, engine and
    simulation code (and the code of level 3, `_level_3_digest`); otherwise made and
    written."""
    key = {
        **_episodes_key(ds, episodes, params, n, seed),
        "level": 3,
        "replay": _level_3_digest(),
    }
    make = lambda: node_table(ds, episodes, params, n, seed, progress)
    return _cached(path, key, "nodes", make, progress)


# ----------------------------------------------------------------------------- main


def remake(path, data=None, progress=sys.stderr) -> bool:
    """Makes the table at `path` again from its own key with the simulation as it is now,
    written there (its key then names the current code), and returns whether its contents
    came out the same: after an edit of the simulation's code, whether the edit changed
    what it computes. A table the current code made is left as it is (True). A level-2
    or level-3 table needs its dataset (`data`, the directory whose shards the key names)."""
    path = Path(path)
    old = json.loads(path.read_text())
    key = old["key"]
    task = registry.get(key["family"])
    params = task.make_params(engine=key["engine"])
    if "episodes" in old or "nodes" in old:
        level = 2 if "episodes" in old else 3
        if data is None:
            raise ValueError(f"{path}: a level-{level} table; pass the dataset it was made from")
        ds = datasets.load(data)
        if ds.shard_hashes != key["dataset"]:
            raise ValueError(f"{path} was made from other data than {data}")
        field = "episodes" if level == 2 else "nodes"
        made = {int(e.split("/")[0]) for e in old[field]}
        episodes = np.array(sorted(made), np.int64)
        again = load_or_make_episodes if level == 2 else load_or_make_nodes
        again(path, ds, episodes, params, key["n"], key["seed"], progress)
    else:
        load_or_make(path, task, params, key["configs"], key["n"], key["seed"], progress)
        field = "configs"
    return json.loads(path.read_text())[field] == old[field]  # as written: tuples are lists


def main(argv=None) -> int:
    """python -m eval.truth --task plug --configs seen --n 48 --out eval/results/truth_plug_seen.json
    python -m eval.truth --remake eval/results/truth_plug_seen_episodes.json --data runs/eval/plug_seen"""
    import argparse

    from vinejax import runtime

    runtime.configure()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", choices=registry.names())
    ap.add_argument("--configs", default="seen", help="seen | unseen | comma-separated names")
    ap.add_argument("--n", type=int, default=48, help="episodes per (configuration, path)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--engine", choices=("mjx", "c"), default="c")
    ap.add_argument("--out")
    ap.add_argument(
        "--remake",
        metavar="TABLE",
        help="make this table again from its own key (after an edit of the simulation) "
        "and say whether its contents changed",
    )
    ap.add_argument("--data", help="with --remake of a level-2 table: its dataset")
    args = ap.parse_args(argv)
    if args.remake:
        same = remake(args.remake, args.data)
        print(f"{args.remake}: {'contents unchanged' if same else 'contents CHANGED'}")
        return 0 if same else 1
    if not (args.task and args.out):
        ap.error("--task and --out are required (or --remake TABLE)")
    task = registry.get(args.task)
    configs = resolve_configs(task, args.configs)
    params = task.make_params(engine=args.engine)
    load_or_make(args.out, task, params, configs, args.n, args.seed)
    return 0


def resolve_configs(task, spec: str) -> tuple[str, ...]:
    """Configuration names of "seen", "unseen" or a comma-separated list."""
    task = registry.get(task)
    if spec in ("seen", "unseen"):
        return tuple(getattr(task, spec))
    names = tuple(spec.split(","))
    for name in names:
        task.config(name)  # raises naming an unknown one
    return names


if __name__ == "__main__":
    sys.exit(main())
