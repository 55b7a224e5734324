"""The System 2 evaluation's metrics and ground truth (eval/), on tables small enough to
compute by hand."""

import io
import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval import planning as P
from eval import system2 as E
from eval import truth as T
from vinejax.data import datasets
from vinejax.data import ground_truth as GT
from vinejax.envs import plug
from vinejax.scene import text
from vinejax.system2 import model as M

# ----------------------------------------------------------------------------- calibration


def test_ece_of_a_hand_binned_example():
    v = [0.05, 0.15, 0.15, 0.95, 1.0]
    p = [0.0, 0.2, 0.3, 1.0, 0.8]
    # bins: [0, .1): |.05 - 0| x1; [.1, .2): |.15 - .25| x2; [.9, 1]: |.975 - .9| x2
    expected = (0.05 + 2 * 0.1 + 2 * 0.075) / 5
    assert E.expected_calibration_error(v, p) == pytest.approx(expected)


def test_ece_is_zero_when_v_is_the_truth_within_each_bin_and_sees_bias():
    v = np.array([0.1, 0.3, 0.3, 0.7])
    assert E.expected_calibration_error(v, v) == pytest.approx(0.0)
    assert E.expected_calibration_error(v, v - 0.05) == pytest.approx(0.05)


def test_ece_floor_is_what_a_calibrated_v_scores_and_shrinks_with_more_nodes():
    v = np.linspace(0.02, 0.98, 50)
    few, many = E.ece_floor(v), E.ece_floor(np.tile(v, 40))
    assert 0 < many < few < 0.2
    # by hand for one node at V = 0.5 in its own bin: |0.5 - outcome| = 0.5 whatever it is
    assert E.ece_floor([0.5], draws=20) == pytest.approx(0.5)
    # a calibrated V's ECE against its own Bernoulli outcomes sits at the floor
    rng = np.random.default_rng(3)
    big = np.tile(v, 40)
    seen = [E.expected_calibration_error(big, rng.random(len(big)) < big) for _ in range(50)]
    assert np.mean(seen) == pytest.approx(many, rel=0.25)


def test_node_means_forgive_a_sharp_v_but_not_a_biased_one():
    # one truth p = 0.5 for a group whose nodes V tells apart (0.1 or 0.9, as many of each):
    # calibrated (its mean is 0.5), yet 0.4 off node by node
    groups = ["a"] * 4 + ["b"] * 2
    v = np.array([0.1, 0.9, 0.1, 0.9, 0.7, 0.7])
    p = np.array([0.5, 0.5, 0.5, 0.5, 0.8, 0.8])
    assert E.expected_calibration_error(v, p) == pytest.approx((4 * 0.4 + 2 * 0.1) / 6)
    # group means 0.5 and 0.7 in their own bins: only b's 0.1 bias is left, 2 nodes of 6
    assert E.grouped_calibration_error(v, p, groups) == pytest.approx(2 * 0.1 / 6)
    assert E.grouped_calibration_error(p, p, groups) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="one group per value"):
        E.grouped_calibration_error(v, p, groups[:-1])


def test_data_node_means_score_the_reference_rows_success_rate_of_each_group():
    # group a: 3 of 4 reference rows succeeded (0.75) against p 0.5; b: 1 of 2 against 0.5;
    # c has no reference row and is left out
    groups, p = ["a", "a", "b", "c"], np.array([0.5, 0.5, 0.5, 0.9])
    ref_groups = ["a"] * 4 + ["b"] * 2
    ref_success = [1, 1, 1, 0, 1, 0]
    err, scored = E.data_node_means_error(groups, p, ref_groups, ref_success)
    assert scored == 3
    assert err == pytest.approx(2 * 0.25 / 3)
    assert E.data_node_means_error(["c"], [0.9], ref_groups, ref_success)[1] == 0


def test_reliability_bins_are_the_bins_ece_sums_over():
    v = np.array([0.05, 0.15, 0.12, 0.95, 1.0])
    p = np.array([0.0, 0.3, 0.1, 1.0, 0.8])
    rows = E.reliability(v, {"p": p})
    assert [r["n"] for r in rows] == [1, 2, 2] and rows[2]["bin"] == [0.9, 1.0]
    assert rows[1]["v"] == pytest.approx(0.135) and rows[1]["p"] == pytest.approx(0.2)
    ece = sum(r["n"] * abs(r["v"] - r["p"]) for r in rows) / len(v)
    assert ece == pytest.approx(E.expected_calibration_error(v, p))


def test_ece_refuses_mismatched_inputs_and_values_that_are_not_probabilities():
    with pytest.raises(ValueError, match="equal"):
        E.expected_calibration_error([0.1, 0.2], [0.1])
    with pytest.raises(ValueError, match="1 values outside"):
        E.expected_calibration_error([0.1, np.nan], [0.1, 0.2])  # would take some bin
    with pytest.raises(ValueError, match=r"1 references outside \[0, 1\] \(the first: 1.5"):
        E.expected_calibration_error([0.1, 0.2], [1.5, 0.2])


# ----------------------------------------------------------------------------- ranking


def test_spearman_within_configurations_sees_siblings_ranked_backwards():
    """Nine configurations of two first-step children, truths 0.15 apart within each and
    far apart between them; V ranks every pair backwards. Pooled, rho still passes issue
    16's 0.8 (it ranks the configurations); within each configuration it is -1."""
    v, truth, groups = [], [], []
    for c in range(9):
        for edge, offset in ((0, 0.0), (1, 0.15)):
            truth.append(0.05 + 0.1 * c + offset)
            v.append(0.05 + 0.1 * c + 0.15 - offset)  # the better child gets the lower V
            groups.append((f"config{c}", (edge,)))
    keep = np.ones(len(v), bool)
    pooled, n = E._grouped_spearman(v, truth, groups, keep)
    within, configs = E._spearman_within(v, truth, groups, keep)
    assert n == 18 and pooled > 0.8
    assert configs == 9 and within == pytest.approx(-1.0)
    # one child (no rho) and equal truths (no rho) are left out
    one = E._spearman_within(v[:1], truth[:1], groups[:1], keep[:1])
    assert np.isnan(one[0]) and one[1] == 0
    tied = E._spearman_within([0.2, 0.4], [0.5, 0.5], groups[:2], keep[:2])
    assert np.isnan(tied[0]) and tied[1] == 0


def test_spearman_without_ties_is_one_minus_six_sum_d2_over_n_n2_minus_1():
    x, y = [1.0, 2.0, 3.0, 4.0], [1.0, 3.0, 2.0, 4.0]
    assert E.spearman(x, y) == pytest.approx(1 - 6 * 2 / (4 * 15))


def test_spearman_gives_ties_their_average_rank():
    # ranks of x: 1.5 1.5 3 4; Pearson against 1 2 3 4 by hand: 4.5 / sqrt(4.5 * 5)
    assert E.spearman([1, 1, 2, 3], [10, 20, 30, 40]) == pytest.approx(4.5 / np.sqrt(22.5))


def test_spearman_is_invariant_to_monotone_maps_and_flips_with_order():
    x = np.array([0.2, 0.9, 0.5, 0.1, 0.7])
    y = np.array([0.3, 0.8, 0.4, 0.2, 0.9])
    assert E.spearman(np.exp(x), y**3) == pytest.approx(E.spearman(x, y))
    assert E.spearman(-x, y) == pytest.approx(-E.spearman(x, y))
    assert np.isnan(E.spearman([1, 1, 1], [1, 2, 3]))


# ----------------------------------------------------------------------------- node comparison

N0 = (
    "<node> gripper x8 y3 open held none spam blue medium x4 y6 x5 y7 box yellow large x7 y7 "
    "x8 y8 drawer brown large x6 y6 x9 y12 <sep> spam on_table spam left_of box spam left_of "
    "drawer box in_drawer drawer drawer_open </node>"
)
PUSHED = N0.replace("box yellow large x7 y7 x8 y8", "box yellow large x6 y8 x8 y10")
HOLDING = (
    "<node> gripper x5 y7 closed held spam spam blue medium x4 y6 x5 y7 box yellow large x6 y8 "
    "x8 y10 drawer brown large x6 y6 x9 y12 <sep> spam left_of box spam left_of drawer box "
    "in_drawer drawer drawer_open gripper holding spam </node>"
)


def _node(words):
    ids = text.from_words(words)
    return np.concatenate([ids, np.zeros(text.NODE_LEN - len(ids), ids.dtype)])


def test_same_relations_with_a_moved_box_match_and_measure_the_box_in_bins():
    same, errors = E.compare_nodes(_node(PUSHED), _node(N0))
    assert same
    # the box moved by (1, 1, 0, 2) bins; spam and drawer did not move
    assert sorted(errors) == pytest.approx([0.0, 0.0, 1.0])


def test_other_relations_do_not_match():
    same, _ = E.compare_nodes(_node(HOLDING), _node(N0))
    assert not same


def test_an_unparseable_prediction_is_a_miss_without_boxes():
    broken = _node(N0)
    broken[0] = text.ID["<edge>"]
    assert E.compare_nodes(broken, _node(N0)) == (False, [])


# ----------------------------------------------------------------------------- world-model input


def test_history_to_edge_ends_with_the_edge_of_the_row():
    node = _node(N0)
    edge = text.from_words("<edge> push box </edge>")
    edge = np.concatenate([edge, np.zeros(text.EDGE_LEN - len(edge), edge.dtype)])
    nodes = jnp.asarray(np.stack([node, _node(PUSHED), _node(HOLDING)])[None], jnp.int32)
    edges = jnp.asarray(np.stack([edge, edge, edge])[None], jnp.int32)
    batch = datasets.Sys2Batch(
        node=nodes[:, 1],
        edge=edges[:, 1],
        next_node=nodes[:, 2],
        nodes=nodes,
        edges=edges,
        k=jnp.array([1]),
        instruction=jnp.zeros((1, text.INSTR_LEN), jnp.int32),
        s0=jnp.zeros((1, 4)),
        reward=jnp.zeros(1),
        terminal=jnp.zeros(1, bool),
    )
    body = np.asarray(E.history_to_edge(batch, 400))[0]
    visible = body[body != text.PAD]
    strip = lambda t: t[t != text.PAD]
    expected = np.concatenate([strip(node), strip(edge), strip(_node(PUSHED)), strip(edge)])
    np.testing.assert_array_equal(visible, expected)
    assert np.all(body[len(visible) :] == text.PAD)


# ----------------------------------------------------------------------------- ground truth


def test_rates_count_the_episodes_alive_at_each_node():
    # episode 0 succeeds; 1 fails on its second edge; 2 on its first; 3 is another path
    rates = GT._rates(
        ("a", "b"),
        path_ids=np.array([0, 0, 0, 1]),
        success=np.array([True, False, False, False]),
        cause=np.array([-1, 0, 0, 0]),
        cause_names=("jammed",),
        edges_done=np.array([2, 1, 0, 3]),
        plan_lens=[2, 3],
    )
    assert rates[0].reached == (3, 2, 1)
    assert rates[1].reached == (1, 1, 1, 1)


PATHS = {
    "a": {"plan": [[0, 1, 0], [1, 1, 0]], "n": 10, "successes": 8, "reached": [10, 9, 8]},
    "b": {"plan": [[0, 1, 0], [1, 2, 0]], "n": 10, "successes": 2, "reached": [10, 10, 2]},
    "c": {"plan": [[0, 2, 0], [1, 2, 0]], "n": 10, "successes": 5, "reached": [10, 6, 5]},
}
WEIGHTS = {"a": 0.25, "b": 0.25, "c": 0.5}


def test_node_truth_at_the_root_is_the_schedule_weighted_success():
    mix, best = T.node_truth(PATHS, WEIGHTS, [])
    assert mix == pytest.approx(0.25 * 0.8 + 0.25 * 0.2 + 0.5 * 0.5)
    assert best == pytest.approx(0.8)


def test_node_truth_after_a_prefix_conditions_on_being_alive_there():
    mix, best = T.node_truth(PATHS, WEIGHTS, [[0, 1, 0]])
    assert mix == pytest.approx((0.25 * 0.8 + 0.25 * 0.2) / (0.25 * 0.9 + 0.25 * 1.0))
    assert best == pytest.approx(8 / 9)
    mix, best = T.node_truth(PATHS, WEIGHTS, [[0, 2, 0]])
    assert mix == pytest.approx(5 / 6)
    assert best == pytest.approx(5 / 6)


def test_node_truth_of_a_prefix_no_path_begins_with_is_nan():
    assert all(np.isnan(x) for x in T.node_truth(PATHS, WEIGHTS, [[3, 3, 3]]))


def test_rows_read_level_2_from_their_own_episode_and_level_1_from_their_configuration():
    """Episode 0 has a level-2 table (path "a" certain to fail there), episode 1 none."""
    plan = np.array([[[0, 1, 0], [1, 1, 0]]] * 2)
    episodes = types.SimpleNamespace(
        plan=plan, plan_len=np.array([2, 2]), config_id=np.array([0, 0]), edge=plan
    )
    ds = types.SimpleNamespace(manifest={"task": "plug"}, episodes=episodes)
    table = types.SimpleNamespace(episode=np.array([0, 0, 1]), k=np.array([0, 1, 1]))
    config = plug.CONFIG_NAMES[0]
    doomed = {**PATHS, "a": {**PATHS["a"], "successes": 0, "reached": [10, 0, 0]}}
    t = E.row_truth(ds, table, {config: PATHS}, {config: WEIGHTS}, own={"0": doomed})
    level1 = [T.node_truth(PATHS, WEIGHTS, p)[0] for p in ([], [[0, 1, 0]], [[0, 1, 0]])]
    np.testing.assert_allclose(t["mix"], level1)
    assert t["own"][0] == pytest.approx(0.25 * 0.0 + 0.25 * 0.2 + 0.5 * 0.5)
    assert t["own"][1] == pytest.approx(0.2)  # after the first edge only "b" is alive
    assert np.isnan(t["own"][2])


def test_rows_read_level_3_from_their_own_node_with_every_continuation_alive_there():
    """Node 0/1 continues along "a" (3 of 4 succeed) and "b" (1 of 4); node 1/1 has no
    entry. Level 3 mixes the continuations by the schedule's shares alone."""
    plan = np.array([[[0, 1, 0], [1, 1, 0]]] * 2)
    episodes = types.SimpleNamespace(
        plan=plan, plan_len=np.array([2, 2]), config_id=np.array([0, 0]), edge=plan
    )
    ds = types.SimpleNamespace(manifest={"task": "plug"}, episodes=episodes)
    table = types.SimpleNamespace(episode=np.array([0, 1]), k=np.array([1, 1]))
    rate = lambda s: {"plan": [[1, 1, 0]], "n": 4, "successes": s, "reached": [4, 4]}
    states = {"0/1": {"a": rate(3), "b": rate(1)}}
    config = plug.CONFIG_NAMES[0]
    t = E.row_truth(ds, table, {}, {config: WEIGHTS}, states=states)
    assert t["state"][0] == pytest.approx((0.25 * 0.75 + 0.25 * 0.25) / 0.5)
    assert np.isnan(t["state"][1])


def test_a_truth_table_of_other_simulation_source_is_remade(tmp_path, monkeypatch):
    assert len(T.simulation_digest()) == 64
    made = []
    monkeypatch.setattr(T, "truth_table", lambda *a, **k: made.append(1) or {"c": {}})
    params = types.SimpleNamespace(engine="c")
    path = tmp_path / "truth.json"
    T.load_or_make(path, "plug", params, ["c"], n=4, progress=None)
    T.load_or_make(path, "plug", params, ["c"], n=4, progress=None)
    assert len(made) == 1  # same key: reused
    monkeypatch.setattr(T, "simulation_digest", lambda: "other physics")
    said = io.StringIO()
    T.load_or_make(path, "plug", params, ["c"], n=4, progress=said)
    assert len(made) == 2
    # the message names the field that changed, not the whole key
    assert "another simulation (" in said.getvalue() and '-> "other physics")' in said.getvalue()
    assert "configs" not in said.getvalue()


def test_an_evaluation_reads_only_a_truth_table_of_its_family_engine_and_physics(tmp_path):
    path = tmp_path / "truth.json"
    key = {"family": "plug", "engine": "c", "simulation": T.simulation_digest(), "n": 4}
    path.write_text(json.dumps({"key": key, "configs": {"c": {}}}))
    assert T.read_table(path, "plug", "c") == {"c": {}}
    with pytest.raises(ValueError, match=f'{path}: .*family \\("plug" -> "drawer"\\)'):
        T.read_table(path, "drawer", "c")
    with pytest.raises(ValueError, match='engine \\("c" -> "mjx"\\)'):
        T.read_table(path, "plug", "mjx")
    path.write_text(json.dumps({"key": {**key, "simulation": "old"}, "configs": {}}))
    with pytest.raises(ValueError, match="another simulation"):
        T.read_table(path, "plug", "c")
    path.write_text(json.dumps({"configs": {}}))  # no key at all
    with pytest.raises(ValueError, match=str(path)):
        T.read_table(path, "plug", "c")


def test_the_simulation_digest_reads_code_not_comments_docstrings_or_layout():
    code = 'def f(x):\n    """Doubles."""\n    return 2 * x  # why\n'
    same = "def f(x):\n    return 2*x\n"
    assert T._code(code) == T._code(same)
    assert T._code(code) != T._code("def f(x):\n    return 3 * x\n")
    assert T._code('x = 1\n"""not a docstring: a statement after code"""\n') != T._code("x = 1\n")


def test_the_level_3_digest_reads_the_functions_that_make_the_table(monkeypatch):
    """Level-3 tables name the code of the functions that make them (jitted ones read
    through their wrapper): the digest is stable, and a function added to them counts."""
    mine = T._level_3_digest()
    assert T._states_at in T._LEVEL_3 and mine == T._level_3_digest()
    monkeypatch.setattr(T, "_LEVEL_3", (*T._LEVEL_3, T.node_truth))
    assert T._level_3_digest() != mine


def test_a_remade_table_says_whether_the_simulation_changed_what_it_computes(tmp_path, monkeypatch):
    path = tmp_path / "truth.json"
    rates = {"c": {"p": {"n": 4, "successes": 1, "reached": (4, 2)}}}  # a tuple, as Rates hold
    monkeypatch.setattr(T, "truth_table", lambda *a, **k: rates)
    T.load_or_make(path, "plug", plug.make_params(engine="c"), ["c"], n=4, progress=None)
    monkeypatch.setattr(T, "simulation_digest", lambda: "edited source")
    assert T.remake(path, progress=None)  # same rates: contents unchanged
    assert json.loads(path.read_text())["key"]["simulation"] == "edited source"
    monkeypatch.setattr(T, "simulation_digest", lambda: "other physics")
    other = {"c": {"p": {"n": 4, "successes": 2, "reached": (4, 2)}}}
    monkeypatch.setattr(T, "truth_table", lambda *a, **k: other)
    assert not T.remake(path, progress=None)
    assert json.loads(path.read_text())["configs"]["c"]["p"]["successes"] == 2


def test_bucketed_model_calls_return_rows_in_their_input_order():
    # histories of 3 episodes with 1, 2 and 3 nodes of 50 tokens (1 edge token each)
    nodes = np.zeros((3, 4, 50), np.int32)
    edges = np.zeros((3, 4, 1), np.int32)
    for e in range(3):
        nodes[e, : e + 1] = 5
        edges[e, : e + 1] = 6
    table = types.SimpleNamespace(
        episode=np.array([2, 0, 1, 2]),
        k=np.array([1, 0, 0, 0]),
        node_tokens=nodes,
        edge_tokens=edges,
        next_node=np.tile(np.arange(1, 5), (3, 1)),  # no <done>: n_k+1 follows e_k
    )
    lengths = E.losses.history_lengths(table)
    np.testing.assert_array_equal(lengths, [152, 51, 101, 101])
    seen_bounds = []

    def fn(params, cfg, stats, table, rows):
        seen_bounds.append((cfg.max_len, int(lengths[np.asarray(rows)].max())))
        return rows * 10

    rows = np.array([3, 0, 2, 1])
    out = E._batched(fn, None, M.TINY, None, table, rows, buckets=(120, 200, 300), batch=2)
    np.testing.assert_array_equal(out, rows * 10)
    assert all(longest <= bound for bound, longest in seen_bounds)


def test_plan_rates_of_a_listed_plan_are_its_path_rates():
    """An arbitrary plan runs as a path's plan does: for a listed path, the same episodes."""
    params = plug.make_params(engine="c", threads=1)
    config = "seen/A/2s"
    name, (plan, plan_len) = plug.TASK.paths(plug.TASK.config(config))[0]
    edges = np.asarray(plan)[:plan_len]
    key = jax.random.key(1)
    (path,) = GT.continuations(plug, params, config, edges, n=4, key=key)
    (same,) = GT.plan_rates(plug, params, config, [edges.tolist()], n=4, key=key)
    assert path.path == name and same.path == "0"
    assert (same.n, same.successes, same.reached) == (path.n, path.successes, path.reached)
    with pytest.raises(ValueError, match="plan 0 has 9 edges"):
        GT.plan_rates(plug, params, config, [[[0, 0, 0]] * 9], n=1)


def test_an_evaluation_keeps_the_rows_another_wrote_since_it_started(tmp_path):
    out = tmp_path / "system2.json"
    row = lambda family, ece: {
        "family": family,
        "split": "seen",
        "variant": "Full",
        "tau_e": 0.5,
        "value_ece": ece,
    }
    out.write_text(json.dumps({"rows": [row("plug", 0.1)], "runs": [], "evaluated_on": "x"}))
    mine = E._merged(out, {"date": "now"}, [row("drawer", 0.2)], [{"run": "d"}])
    # plug was re-evaluated by another call meanwhile
    out.write_text(json.dumps({**mine, "rows": [row("plug", 0.3), row("drawer", 0.2)]}))
    again = E._merged(out, {"date": "later"}, [row("drawer", 0.4)], [{"run": "d"}])
    assert sorted((r["family"], r["value_ece"]) for r in again["rows"]) == [
        ("drawer", 0.4),
        ("plug", 0.3),
    ]
    assert again["evaluated_on"] == "x" and again["date"] == "later"
    assert again["runs"] == [{"run": "d"}]
    # another training seed of one (variant, tau_e) is a row of its own; no seed means 0
    seeded = E._merged(
        out, {}, [row("plug", 0.5) | {"seed": 1}, row("plug", 0.6) | {"seed": 0}], []
    )
    assert sorted(
        (r.get("seed"), r["value_ece"]) for r in seeded["rows"] if r["family"] == "plug"
    ) == [
        (0, 0.6),
        (1, 0.5),
    ]


# ----------------------------------------------------------------------------- planning regret


def _paths(*counts):
    return {f"p{i}": {"successes": k, "n": n} for i, (k, n) in enumerate(counts)}


def test_regret_is_the_best_paths_rate_minus_the_followed_ones():
    paths = _paths((30, 48), (45, 48))
    r = P.regret(paths, "p0")
    assert (r["best_path"], r["best_success"], r["success"]) == ("p1", 45 / 48, 30 / 48)
    assert r["regret"] == pytest.approx(15 / 48)
    assert P.regret(paths, None)["regret"] == pytest.approx(45 / 48)  # off-path, no success given
    assert P.regret(paths, None, success=0.5)["regret"] == pytest.approx(45 / 48 - 0.5)


def test_regret_floor_of_two_equal_paths_is_the_mean_of_a_positive_part():
    # max(X, Y) - X for X, Y ~ N(p, p(1 - p) / n) independent: E = sd(Y - X) / sqrt(2 pi)
    n, p = 400, 0.5
    expected = np.sqrt(2 * p * (1 - p) / n) / np.sqrt(2 * np.pi)
    floor = P.regret_floor(_paths((200, n), (200, n)), draws=40_000)
    assert floor == pytest.approx(expected, rel=0.05)
    # a quarter of the noise with 16x the episodes; a lone or a far better path: none
    assert P.regret_floor(_paths((3200, 16 * n), (3200, 16 * n)), draws=40_000) == pytest.approx(
        expected / 4, rel=0.05
    )
    assert P.regret_floor(_paths((24, 48))) == 0.0
    assert P.regret_floor(_paths((46, 48), (5, 48))) < 1e-3
