"""System 2 model, losses, decoding, variants and training, on tiny configs.

Data: a hand-built D_sys2 table of drawer episodes whose node strings are real phi
outputs (copied from a C-engine collection), so every node parses."""

import dataclasses
import functools
import itertools
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vinejax import checkpoint, cli
from vinejax.data import datasets
from vinejax.envs import registry
from vinejax.scene import graph as G
from vinejax.scene import text
from vinejax.system2 import Path, SearchConfig, SearchRoot, search, variants
from vinejax.system2 import decode as D
from vinejax.system2 import losses as Lo
from vinejax.system2 import model as M
from vinejax.system2 import training as T
from vinejax.system2.tree import extend_paths

CFG = M.Config(d_model=32, n_layers=2, n_heads=2, n_kv_heads=1, d_ff=64, max_len=256)


@functools.cache
def model_params():
    """The tiny model's parameters, made on first use: an eager init compiles each of its
    random draws (seconds on a CPU), and every pytest worker imports every test file.
    Eager even when first asked for inside a traced function, so no tracer is cached."""
    with jax.ensure_compile_time_eval():
        return M.init_model(jax.random.key(0), CFG)


TRAIN = T.TrainConfig(
    model=CFG, steps=6, batch_size=4, warmup=2, log_every=2, eval_every=3, save_every=2
)
DRAWER = registry.get("drawer")
PLUG = registry.get("plug")

# ----------------------------------------------------------------------------- data

N0 = (
    "<node> gripper x8 y3 open held none spam blue medium x4 y6 x5 y7 box yellow large x7 y7 "
    "x8 y8 drawer brown large x6 y6 x9 y12 <sep> spam on_table spam left_of box spam left_of "
    "drawer box in_drawer drawer drawer_open </node>"
)
PUSHED = (
    "<node> gripper x7 y8 open held none spam blue medium x4 y6 x5 y7 box yellow large x6 y8 "
    "x8 y10 drawer brown large x6 y6 x9 y12 <sep> spam on_table spam left_of box spam left_of "
    "drawer box in_drawer drawer drawer_open </node>"
)
HOLDING = (
    "<node> gripper x5 y7 closed held spam spam blue medium x4 y6 x5 y7 box yellow large x6 y8 "
    "x8 y10 drawer brown large x6 y6 x9 y12 <sep> spam left_of box spam left_of drawer box "
    "in_drawer drawer drawer_open gripper holding spam </node>"
)
PUT = (
    "<node> gripper x8 y8 open held none spam blue medium x7 y7 x8 y8 box yellow large x6 y8 "
    "x8 y10 drawer brown large x6 y6 x9 y12 <sep> spam in_drawer box in_drawer drawer "
    "drawer_open </node>"
)
CLOSED = (
    "<node> gripper x8 y8 open held none spam blue medium x7 y9 x8 y10 box yellow large x6 y10 "
    "x9 y12 drawer brown large x5 y8 x10 y15 <sep> spam in_drawer box in_drawer drawer "
    "drawer_closed </node>"
)
HELD_EARLY = (
    "<node> gripper x5 y6 closed held spam spam blue medium x4 y6 x5 y7 box yellow large x7 y7 "
    "x8 y8 drawer brown large x6 y6 x9 y12 <sep> spam left_of box spam left_of drawer box "
    "in_drawer drawer drawer_open gripper holding spam </node>"
)
BLOCKED = (
    "<node> gripper x8 y7 closed held spam spam blue medium x7 y6 x9 y8 box yellow large x7 y7 "
    "x8 y8 drawer brown large x6 y6 x9 y12 <sep> box in_drawer box left_of spam drawer left_of "
    "spam drawer drawer_open gripper holding spam </node>"
)
FAILED = (
    "<node> gripper x7 y8 open held none spam blue medium x7 y7 x9 y8 box yellow large x6 y8 "
    "x8 y10 drawer brown large x5 y8 x10 y15 <sep> box in_drawer box left_of spam drawer "
    "left_of spam drawer drawer_closed </node>"
)
INSTRUCTION = "<instr> put spam drawer close drawer </instr>"


def _tokens(words: str, length: int) -> np.ndarray:
    ids = text.from_words(words)
    return np.pad(ids, (0, length - len(ids)))


# (nodes, edges, success): a success pushes the box aside; a failure puts the can beside it
# and closes the drawer on it. The 3-edge ones are for the first-exit targets by hand.
EPISODES = (
    (
        (N0, PUSHED, HOLDING, PUT, CLOSED),
        ("push box", "pick spam", "put spam drawer centre", "close drawer", "<done>"),
        True,
    ),
    (
        (N0, HELD_EARLY, BLOCKED, FAILED),
        ("pick spam", "put spam drawer beside", "close drawer"),
        False,
    ),
    ((N0, PUSHED, HOLDING), ("push box", "pick spam", "<done>"), True),
    ((N0, PUSHED, HOLDING, FAILED), ("push box", "pick spam", "close drawer"), False),
)


def _table(episodes, s0_seed: int = 0) -> datasets.Sys2Table:
    """A Sys2Table laid out as datasets.sys2_table lays one out."""
    e = len(episodes)
    node_tokens = np.zeros((e, datasets.MAX_NODES, text.NODE_LEN), np.int32)
    edge_tokens = np.zeros((e, datasets.MAX_TUPLES, text.EDGE_LEN), np.int32)
    next_node = np.zeros((e, datasets.MAX_TUPLES), np.int32)
    terminal = np.zeros((e, datasets.MAX_TUPLES), bool)
    reward = np.zeros((e, datasets.MAX_TUPLES), np.float32)
    rows_e, rows_k = [], []
    for i, (nodes, edges, success) in enumerate(episodes):
        for k, n in enumerate(nodes):
            node_tokens[i, k] = _tokens(n, text.NODE_LEN)
        for k, word in enumerate(edges):
            edge_tokens[i, k] = _tokens(f"<edge> {word} </edge>", text.EDGE_LEN)
            next_node[i, k] = k if word == "<done>" else k + 1
            rows_e.append(i)
            rows_k.append(k)
        terminal[i, len(edges) - 1] = True
        reward[i, len(edges) - 1] = float(success)
    s0 = np.asarray(jax.random.normal(jax.random.key(s0_seed), (e, DRAWER.obs_dim)))
    instruction = np.stack([_tokens(INSTRUCTION, text.INSTR_LEN)] * e)
    return datasets.Sys2Table(
        episode=jnp.asarray(rows_e, jnp.int32),
        k=jnp.asarray(rows_k, jnp.int32),
        node_tokens=jnp.asarray(node_tokens),
        edge_tokens=jnp.asarray(edge_tokens),
        next_node=jnp.asarray(next_node),
        terminal=jnp.asarray(terminal),
        reward=jnp.asarray(reward),
        instruction=jnp.asarray(instruction),
        s0=jnp.asarray(s0, jnp.float32),
    )


TABLE = _table(EPISODES)
ALL_ROWS = jnp.arange(TABLE.episode.shape[0])
_rows = jax.jit(lambda batch: Lo.training_rows(batch, CFG.max_len))
_forward = jax.jit(lambda p, i, s, b: M.apply_model(p, CFG, i, s, b))


# ----------------------------------------------------------------------------- model


def _random_rows(key, b=2, t=48):
    k1, k2, k3 = jax.random.split(key, 3)
    body = jax.random.randint(k1, (b, t), text.SEP + 1, text.VOCAB_SIZE)
    body = jnp.where(jax.random.uniform(k2, (b, t)) < 0.3, text.PAD, body)  # invisible
    instruction = jnp.asarray(np.stack([_tokens(INSTRUCTION, text.INSTR_LEN)] * b))
    return instruction, jax.random.normal(k3, (b, DRAWER.obs_dim)), body


def test_config_rejects_bad_sizes():
    with pytest.raises(ValueError, match="n_heads"):
        M.Config(d_model=30, n_heads=4)
    with pytest.raises(ValueError, match="max_len"):
        M.Config(max_len=50)
    instruction, s0, body = _random_rows(jax.random.key(0))
    with pytest.raises(ValueError, match="body: unknown token id 93 at row 1, position 5"):
        M.apply_model(model_params(), CFG, instruction, s0, body.at[1, 5].set(text.VOCAB_SIZE))
    bad = body.at[1, 5].set(text.VOCAB_SIZE)  # a constant of a jitted closure: still known
    with pytest.raises(ValueError, match="body: unknown token id 93 at row 1, position 5"):
        jax.jit(lambda p: M.apply_model(p, CFG, instruction, s0, bad))(model_params())
    with pytest.raises(ValueError, match="s0 has 200 features"):
        M.apply_model(
            model_params(),
            CFG,
            *_random_rows(jax.random.key(0))[:1],
            jnp.zeros((2, 200)),
            jnp.zeros((2, 4), jnp.int32),
        )


@pytest.mark.parametrize("unroll", [False, True], ids=["scan", "per-layer cache"])
def test_prefill_and_decode_steps_match_the_full_forward_pass(unroll):
    """Also after swapping the rows with take_rows, in both cache layouts."""
    instruction, s0, body = _random_rows(jax.random.key(1))
    full = _forward(model_params(), instruction, s0, body)
    cfg = dataclasses.replace(CFG, unroll_cached=unroll)
    split = 20
    prefill = jax.jit(lambda i, s, b: M.prefill(model_params(), cfg, i, s, b, extra=28))
    state, first = prefill(instruction, s0, body[:, :split])
    visible = np.asarray(body) != text.PAD
    for b in range(2):
        last = np.nonzero(visible[b, :split])[0].max()
        np.testing.assert_allclose(first.logits[b], full.logits[b, last], atol=1e-5)
    swap = jnp.array([1, 0])
    state, body, visible = M.take_rows(state, swap), body[swap], visible[swap]
    full = jax.tree.map(lambda a: a[swap], full)
    step = jax.jit(lambda s, t: M.decode_step(model_params(), cfg, s, t))
    for t in range(split, body.shape[1]):
        state, h = step(state, body[:, t])
        for b in np.nonzero(visible[:, t])[0]:
            np.testing.assert_allclose(h.logits[b], full.logits[b, t], atol=1e-5)
            np.testing.assert_allclose(h.value[b], full.value[b, t], atol=1e-6)
            np.testing.assert_allclose(h.failure[b], full.failure[b, t], atol=1e-5)


@pytest.mark.parametrize("unroll", [False, True], ids=["scan", "per-layer cache"])
def test_rows_keep_different_numbers_of_a_fed_block_as_if_fed_only_those(unroll):
    """decode_block then keep_first: the kept tokens read as in the full forward pass and
    the dropped ones (junk here) leave no trace on the tokens fed after them."""
    instruction, s0, body = _random_rows(jax.random.key(3))
    full = _forward(model_params(), instruction, s0, body)
    cfg = dataclasses.replace(CFG, unroll_cached=unroll)
    split, block = 20, 4
    prefill = jax.jit(lambda i, s, b: M.prefill(model_params(), cfg, i, s, b, extra=28 + block))
    state, _ = prefill(instruction, s0, body[:, :split])
    state = M.per_row_ends(state)
    feed = jax.jit(lambda s, t: M.decode_block(model_params(), cfg, s, t))
    keep = jax.jit(lambda s, k: M.keep_first(s, block, k))
    junk = np.asarray(jax.random.randint(jax.random.key(4), (64, 2, block), 1, text.VOCAB_SIZE))
    rng, at, ids = np.random.default_rng(0), np.full(2, split), np.asarray(body)
    for i in itertools.count():
        if (at >= body.shape[1]).all():
            break
        kept = np.minimum(rng.integers(1, block + 1, 2), body.shape[1] - at)
        tokens = junk[i].copy()
        for b in range(2):
            tokens[b, : kept[b]] = ids[b, at[b] : at[b] + kept[b]]
        state, h = feed(state, jnp.asarray(tokens))
        for b in range(2):
            for j in range(kept[b]):
                if ids[b, at[b] + j] != text.PAD:
                    np.testing.assert_allclose(h.logits[b, j], full.logits[b, at[b] + j], atol=1e-5)
                    np.testing.assert_allclose(h.value[b, j], full.value[b, at[b] + j], atol=1e-6)
        state, at = keep(state, jnp.asarray(kept)), at + kept
        assert (np.asarray(state.cache["end"]) == cfg.prefix_len + at).all()
    whole, _ = prefill(instruction, s0, body)  # the same tokens, none dropped
    np.testing.assert_array_equal(state.position, whole.position)
    np.testing.assert_array_equal(state.keys.sum(1), whole.keys.sum(1))


def test_padding_is_invisible_so_compacted_rows_agree_with_fixed_slots():
    instruction, s0, body = _random_rows(jax.random.key(2))
    full = _forward(model_params(), instruction, s0, body)
    compacted, where = M.compact(body, body.shape[1])
    packed = _forward(model_params(), instruction, s0, compacted)
    for b, t in zip(*np.nonzero(np.asarray(where) >= 0)):
        np.testing.assert_allclose(packed.logits[b, where[b, t]], full.logits[b, t], atol=1e-5)


def test_body_is_causal_and_the_prefix_reaches_every_position():
    instruction, s0, body = _random_rows(jax.random.key(3))
    base = _forward(model_params(), instruction, s0, body)
    later = _forward(model_params(), instruction, s0, body.at[:, 30].set(text.NODE))
    np.testing.assert_array_equal(base.logits[:, :30], later.logits[:, :30])
    assert not np.allclose(base.logits[:, 30:], later.logits[:, 30:])
    # s0 is the last prefix token: the instruction tokens before it see it (bidirectional).
    h1, *_ = M._run(model_params(), CFG, instruction, s0, body, None)
    h2, *_ = M._run(model_params(), CFG, instruction, s0 + 1.0, body, None)
    assert not np.allclose(h1[:, 0], h2[:, 0])


# ----------------------------------------------------------------------------- losses


@jax.jit
def _fit_expectile(y, tau):
    """Gradient descent on a scalar V under the mean expectile loss of targets y."""
    grad = jax.grad(lambda v: jnp.mean(Lo.expectile(y - v, tau)))
    return jax.lax.fori_loop(0, 3000, lambda _, v: v - 0.5 * grad(v), jnp.float32(0.5))


@pytest.mark.parametrize("tau", [0.3, 0.5, 0.7])
def test_expectile_loss_drives_a_scalar_to_the_tau_expectile_of_bernoulli_targets(tau):
    for i, p in enumerate((0.2, 0.5, 0.9)):
        y = jax.random.bernoulli(jax.random.key(i), p, (20_000,)).astype(jnp.float32)
        p_hat = float(y.mean())
        v = float(_fit_expectile(y, tau))
        want = tau * p_hat / (tau * p_hat + (1 - tau) * (1 - p_hat))
        assert abs(v - want) < 1e-4, (tau, p, v, want)
        assert abs(p_hat - p) < 0.02  # and the sample is the Bernoulli(p) it claims


def test_expectile_weighs_under_and_over_estimates_by_tau():
    u = jnp.array([2.0, -2.0])
    np.testing.assert_allclose(Lo.expectile(u, 0.7), [0.7 * 4, 0.3 * 4], rtol=1e-6)


@pytest.mark.parametrize("episode, terminal_y", [(2, 1.0), (3, 0.0)])
def test_first_exit_targets_of_a_three_edge_episode_match_by_hand(episode, terminal_y):
    gamma = 0.9
    rows = jnp.nonzero(TABLE.episode == episode)[0]
    batch = datasets.sys2_batch(TABLE, rows)
    r = _rows(batch)
    body = np.asarray(r.body)
    v_target = np.array([0.2, 0.6, 0.8, 0.4])  # V_target of n_0 .. n_3, by hand
    # V_target read at a position: the value of the node whose </node> sits there.
    ends = [np.nonzero(row == text.END_NODE)[0] for row in body]
    for i in range(3):
        assert body[i, r.node_end[i, 0]] == text.END_NODE
        assert list(ends[i]).index(int(r.node_end[i, 0])) == i  # the </node> of n_k
        edge_ends = list(np.nonzero(body[i] == text.END_EDGE)[0])
        assert edge_ends.index(int(r.edge_end[i, 0])) == i  # the </edge> of e_k
    next_v = np.array(
        [v_target[list(ends[i]).index(int(r.next_end[i, 0]))] for i in range(3)], np.float32
    )
    y = Lo.td_targets(batch.reward, batch.terminal, jnp.asarray(next_v), gamma)
    np.testing.assert_allclose(y, [gamma * 0.6, gamma * 0.8, terminal_y], rtol=1e-6)


@pytest.mark.parametrize("terminal_y", [1.0, 0.0])
def test_lambda_targets_of_a_three_edge_episode_row_match_by_hand(terminal_y):
    gamma, v_next = 0.9, [0.6, 0.8, 0.3, 0.5]  # V_target(n_j+1); j = 2 is terminal
    valid = jnp.array([[True, True, True, False]])
    reward = jnp.array([[0.0, 0.0, terminal_y, 0.0]])
    terminal = jnp.array([[False, False, True, False]])
    y = lambda lam: Lo.lambda_targets(reward, terminal, jnp.array([v_next]), valid, gamma, lam)
    np.testing.assert_allclose(y(0.0)[0, :3], [gamma * 0.6, gamma * 0.8, terminal_y], rtol=1e-6)
    np.testing.assert_allclose(
        y(1.0)[0, :3], [gamma**2 * terminal_y, gamma * terminal_y, terminal_y], rtol=1e-6
    )
    y1 = gamma * (0.5 * 0.8 + 0.5 * terminal_y)
    np.testing.assert_allclose(
        y(0.5)[0, :3], [gamma * (0.5 * 0.6 + 0.5 * y1), y1, terminal_y], rtol=1e-6
    )
    # a row whose last tuple is not terminal (the history was cut) bootstraps there
    cut = Lo.lambda_targets(reward * 0, terminal & False, jnp.array([v_next]), valid, gamma, 1.0)
    np.testing.assert_allclose(cut[0, :3], [gamma**3 * 0.3, gamma**2 * 0.3, gamma * 0.3], rtol=1e-6)


def test_history_lengths_count_the_body_each_row_builds():
    """Whatever the node slots past an episode's chain hold (datasets fills them from its
    final frame), history_lengths counts what each row reads, `<done>` rows included (they
    end at e_k: n_k+1 is n_k), and history_len is the longest."""
    body = np.asarray(_rows(datasets.sys2_batch(TABLE, ALL_ROWS)).body)
    want = (body != text.PAD).sum(1)
    filled = np.asarray(TABLE.node_tokens).copy()
    for i, (nodes, _, _) in enumerate(EPISODES):
        filled[i, len(nodes) :] = filled[i, len(nodes) - 1]
    for table in (TABLE, dataclasses.replace(TABLE, node_tokens=jnp.asarray(filled))):
        np.testing.assert_array_equal(Lo.history_lengths(table), want)
        assert Lo.history_len(table) == want.max()


def test_training_rows_target_exactly_the_edge_and_next_node_tokens():
    batch = datasets.sys2_batch(TABLE, ALL_ROWS)
    r = _rows(batch)
    assert not np.any(r.overflow)
    for i in range(len(ALL_ROWS)):
        e, k = int(TABLE.episode[i]), int(batch.k[i])
        nodes, edges, _ = EPISODES[e]
        want = f"<edge> {edges[k]} </edge>" + ("" if edges[k] == "<done>" else " " + nodes[k + 1])
        got = text.to_words(np.asarray(r.body[i])[np.asarray(r.target[i])])
        assert got == want


def _last_tuples(table):
    """Table rows of each episode's last tuple: the rows episode-row training samples."""
    return jnp.asarray(T.sample_rows(table, T.TrainConfig()), jnp.int32)


def test_an_episode_row_holds_exactly_the_targets_and_nodes_of_its_tuple_rows():
    last = _last_tuples(TABLE)
    batch = datasets.sys2_batch(TABLE, last)
    whole = jax.jit(lambda b: Lo.episode_rows(b, CFG.max_len))(batch)
    for i, row in enumerate(np.asarray(last)):
        e = int(TABLE.episode[row])
        tuples = datasets.sys2_batch(TABLE, jnp.nonzero(TABLE.episode == e)[0])
        r = _rows(tuples)
        want = " ".join(
            text.to_words(np.asarray(r.body[j])[np.asarray(r.target[j])])
            for j in range(len(tuples.k))
        )
        got = text.to_words(np.asarray(whole.body[i])[np.asarray(whole.target[i])])
        assert got == want
        n = len(tuples.k)
        assert np.asarray(whole.valid[i]).tolist() == [j < n for j in range(whole.valid.shape[1])]
        np.testing.assert_array_equal(whole.node_end[i, :n], r.node_end[:, 0])
        np.testing.assert_array_equal(whole.next_end[i, :n], r.next_end[:, 0])
        np.testing.assert_array_equal(whole.edge_end[i, :n], r.edge_end[:, 0])


def test_the_episode_row_loss_is_the_tuple_row_loss_of_all_its_tuples():
    # Causal attention past the prefix: each tuple's terms come out of the shared pass as
    # out of its own row, so the two means agree (weights: one per tuple, one per token).
    cfg = Lo.LossConfig(tau=0.3, gamma=0.9)
    target = jax.tree.map(lambda x: 0.9 * x, model_params())
    last = _last_tuples(TABLE)
    e = TABLE.episode[last]
    # jitted: op by op, the two passes compile hundreds of small programs
    loss = jax.jit(lambda *a, **k: Lo.reduce_sums(Lo.loss_sums(*a, CFG, cfg, **k), cfg)[1])
    batch = datasets.sys2_batch(TABLE, last)
    episode = {"reward": TABLE.reward[e], "terminal": TABLE.terminal[e]}
    whole = loss(model_params(), target, batch, jnp.ones(len(last)), **episode)
    batch = datasets.sys2_batch(TABLE, ALL_ROWS)
    tuples = loss(model_params(), target, batch, jnp.ones(len(ALL_ROWS)))
    for name in ("lm", "value", "failure", "v_mean", "y_mean"):
        assert float(whole[name]) == pytest.approx(float(tuples[name]), rel=1e-5, abs=1e-6), name


def _reference_sums(params, target_params, cfg: Lo.LossConfig) -> dict:
    """loss_sums' sums over every tuple of EPISODES, each tuple's history written out from
    the episode's text (n_0 e_0 ... e_k n_k+1, no n_k+1 after `<done>`) and run as a row of
    its own; targets, labels and read positions from the text, not from the table."""
    forward = jax.jit(lambda p, i, s0, body: M.apply_model(p, CFG, i, s0, body))
    sums = dict.fromkeys(("lm", "lm_n", "value", "failure", "n"), 0.0)
    for i, (nodes, edges, success) in enumerate(EPISODES):
        for k, word in enumerate(edges):
            done, terminal = word == "<done>", k == len(edges) - 1
            parts = [w for j in range(k + 1) for w in (nodes[j], f"<edge> {edges[j]} </edge>")]
            ids = text.from_words(" ".join(parts + ([] if done else [nodes[k + 1]])))
            body = np.full((1, CFG.max_len), text.PAD, np.int32)
            body[0, : len(ids)] = ids
            heads, target = (
                forward(p, TABLE.instruction[i : i + 1], TABLE.s0[i : i + 1], jnp.asarray(body))
                for p in (params, target_params)
            )
            node_ends = np.flatnonzero(ids == text.END_NODE)
            first = np.flatnonzero(ids == text.EDGE)[k]  # e_k's tokens and n_k+1's follow
            logp = np.asarray(jax.nn.log_softmax(heads.logits[0]), np.float64)
            sums["lm"] -= sum(logp[t - 1, ids[t]] for t in range(first, len(ids)))
            sums["lm_n"] += len(ids) - first
            v = float(heads.value[0, node_ends[k]])
            v_next = float(target.value[0, node_ends[k] if done else node_ends[k + 1]])
            u = (float(success) if terminal else cfg.gamma * v_next) - v
            sums["value"] += abs(cfg.tau - (u < 0)) * u * u
            logit = float(heads.failure[0, np.flatnonzero(ids == text.END_EDGE)[k]])
            failed = terminal and not success and not done
            sums["failure"] += np.logaddexp(0.0, logit) - failed * logit
            sums["n"] += 1
    return sums


def test_loss_sums_are_the_sums_of_each_tuples_terms_written_out_by_hand():
    cfg = Lo.LossConfig(tau=0.3, gamma=0.9)
    target = jax.tree.map(lambda x: 0.8 * x + 0.01, model_params())
    want = _reference_sums(model_params(), target, cfg)
    sums = jax.jit(lambda *a, **k: Lo.loss_sums(*a, CFG, cfg, **k))
    tuples = sums(
        model_params(), target, datasets.sys2_batch(TABLE, ALL_ROWS), jnp.ones(len(ALL_ROWS))
    )
    last = _last_tuples(TABLE)
    e = TABLE.episode[last]
    whole = sums(
        model_params(),
        target,
        datasets.sys2_batch(TABLE, last),
        jnp.ones(len(last)),
        reward=TABLE.reward[e],
        terminal=TABLE.terminal[e],
    )
    for got in (tuples, whole):
        for name, value in want.items():
            assert float(got[name]) == pytest.approx(value, rel=2e-5), name


def test_eval_step_loss_is_finite():
    table = _data().val  # the shapes of the training fixture's validation: one compile
    rows = jnp.arange(TRAIN.batch_size)
    m = T.eval_step(
        model_params(), model_params(), table, rows, jnp.ones(len(rows)), None, cfg=TRAIN
    )
    assert np.isfinite(float(m["loss"])) and float(m["lm"]) > 0


# ----------------------------------------------------------------------------- beam search

V_TOY, L_TOY = 4, 3


def _toy(key):
    """A decoder whose next-token logits depend on the whole prefix (through a carry);
    returns it for beam_search and its parts for the numpy reference."""
    ka, kb, ke, k0, kh, km = jax.random.split(key, 6)
    a = jax.random.normal(ka, (5, 5))
    bm = 2.0 * jax.random.normal(kb, (5, V_TOY))
    emb = jax.random.normal(ke, (V_TOY, 5))
    h0 = jax.random.normal(kh, (2, 5))  # two rows
    allowed_tab = jax.random.uniform(km, (L_TOY, V_TOY, V_TOY)) < 0.7  # [i, prev, tok]

    def step(h, parents, tokens):
        h = jnp.tanh(h[parents] @ a + emb[tokens])
        return h, h @ bm

    def allowed(prefix, i):
        prev = jnp.where(i > 0, prefix[:, jnp.maximum(i - 1, 0)], 0)
        return allowed_tab[i, prev]

    return step, h0, h0 @ bm, allowed, (a, bm, emb, h0, allowed_tab)


def _np_log_softmax(logits, ok):
    z = np.where(ok, logits, -np.inf)
    z = z - z[ok].max()
    return np.where(ok, z - np.log(np.exp(z[ok]).sum()), -np.inf)


def _toy_prefix_scores(toy_parts, row, prefix):
    """Brute force in numpy: the masked log-probability of a token prefix of one row."""
    a, bm, emb, h0, tab = (np.asarray(x, np.float64) for x in toy_parts)
    h, total = h0[row], 0.0
    for i, tok in enumerate(prefix):
        total += _np_log_softmax(h @ bm, tab[i, prefix[i - 1] if i else 0] > 0)[tok]
        h = np.tanh(h @ a + emb[tok])
    return total


@pytest.fixture(scope="module")
def toy():
    step, h0, logits0, allowed, parts = _toy(jax.random.key(7))
    scores = [
        {
            q: _toy_prefix_scores(parts, row, q)
            for q in itertools.product(range(V_TOY), repeat=L_TOY)
        }
        for row in range(2)
    ]
    return step, h0, logits0, allowed, parts, scores


def _beam(toy, width):
    step, h0, logits0, allowed, _, _ = toy
    run = jax.jit(lambda c, l0: D.beam_search(step, c, l0, allowed, width, L_TOY))
    return run(jnp.repeat(h0, width, 0), logits0)


def test_wide_beam_search_returns_exactly_the_top_k_of_a_brute_force_enumeration(toy):
    width = V_TOY ** (L_TOY - 1)  # nothing is pruned before the last token
    tokens, logp, valid = _beam(toy, width)
    for row, scores in enumerate(toy[5]):
        finite = sorted(((s, q) for q, s in scores.items() if s > -np.inf), reverse=True)
        k = min(width, len(finite))
        assert int(valid[row].sum()) == k
        got = [tuple(int(x) for x in tokens[row, j]) for j in range(k)]
        assert got == [q for _, q in finite[:k]]
        np.testing.assert_allclose(logp[row, :k], [s for s, _ in finite[:k]], atol=1e-5)


def test_narrow_beam_search_keeps_the_best_prefixes_at_every_step(toy):
    width = 3
    tokens, logp, valid = _beam(toy, width)
    for row, scores in enumerate(toy[5]):
        # Reference: keep the best `width` prefixes by their brute-force scores, token by token.
        beams = [()]
        for _ in range(L_TOY):
            cands = {}
            for b in beams:
                for tok in range(V_TOY):
                    s = _toy_prefix_scores(toy[4], row, b + (tok,))
                    if s > -np.inf:
                        cands[b + (tok,)] = s
            beams = sorted(cands, key=lambda q: -cands[q])[:width]
        got = [tuple(int(x) for x in tokens[row, j]) for j in range(int(valid[row].sum()))]
        assert got == beams
        np.testing.assert_allclose(logp[row, : len(beams)], [scores[q] for q in beams], atol=1e-5)


# ----------------------------------------------------------------------------- constrained edges

J = 4
DEPTH = 2


def _problem(node_words: str):
    node = jnp.asarray(_tokens(node_words, text.NODE_LEN))
    root = SearchRoot(
        node=node,
        instruction=jnp.asarray(_tokens(INSTRUCTION, text.INSTR_LEN)),
        state=jnp.zeros(DRAWER.obs_dim),
    )
    nodes = jnp.zeros((1, DEPTH + 1, text.NODE_LEN), jnp.int32).at[0, 0].set(node)
    path = Path(
        nodes=nodes,
        edges=jnp.zeros((1, DEPTH, text.EDGE_LEN), jnp.int32),
        length=jnp.zeros((1,), jnp.int32),
        node_ids=jnp.full((1, DEPTH + 1), -1, jnp.int32),
    )
    return root, path


_MODELS = {t.name: D.search_models(CFG, t, J) for t in (DRAWER, PLUG)}
_candidates = jax.jit(D.edge_candidates, static_argnums=(0, 2))
_init = jax.jit(M.init_model, static_argnums=1)
_propose = {
    name: jax.jit(lambda p, r, pa, m=m: m.propose(p, None, r, pa)) for name, m in _MODELS.items()
}


def test_edge_candidates_follow_the_grammar_and_the_node():
    tokens, valid = _candidates(DRAWER, jnp.asarray(_tokens(HOLDING, text.NODE_LEN)))
    words = {text.to_words(t) for t, v in zip(np.asarray(tokens), np.asarray(valid)) if v}
    assert "<edge> pick spam </edge>" not in words  # spam is held
    assert "<edge> pick box </edge>" in words and "<edge> <done> </edge>" in words
    assert "<edge> put spam drawer beside </edge>" in words
    assert all(not w.startswith("<edge> insert") for w in words)


def test_a_node_without_the_drawer_takes_no_put_and_a_put_there_does_not_parse():
    # a decoded node may leave the drawer out; a put names it all the same
    no_drawer = "<node> gripper x3 y3 closed held spam spam white little x3 y3 x4 y4 <sep> "
    no_drawer += "gripper holding spam </node>"
    node = jnp.asarray(_tokens(no_drawer, text.NODE_LEN))
    tokens, valid = _candidates(DRAWER, node)
    words = {text.to_words(t) for t, v in zip(np.asarray(tokens), np.asarray(valid)) if v}
    assert not any(w.startswith("<edge> put") for w in words)
    assert "<edge> place spam table </edge>" in words
    put = jnp.asarray(_tokens("<edge> put spam drawer centre </edge>", text.EDGE_LEN))
    with pytest.raises(ValueError, match="drawer.*not in the node"):
        text.parse_edge(put, DRAWER, text.parse_node(node))


def test_an_occupied_socket_takes_no_insert_and_a_seated_charger_is_not_grasped():
    plugged = (
        "<node> gripper x8 y3 open held none small white little x8 y7 x8 y8 "
        "round blue little x5 y8 x6 y8 strip white large x7 y7 x10 y9 "
        "socket_0 white little x8 y8 x8 y8 socket_1 white little x9 y8 x9 y8 <sep> "
        "small inside_socket socket_0 round on_table strip on_table </node>"
    )
    tokens, valid = _candidates(PLUG, jnp.asarray(_tokens(plugged, text.NODE_LEN)))
    words = {text.to_words(t) for t, v in zip(np.asarray(tokens), np.asarray(valid)) if v}
    assert "<edge> insert round socket_1 </edge>" in words
    assert not any(w.startswith("<edge> insert") and "socket_0" in w for w in words)
    # the seated charger is not taken again, the others are
    assert "<edge> grasp small </edge>" not in words
    assert "<edge> grasp round </edge>" in words


@pytest.mark.parametrize("preconditions", [False, True])
def test_every_demonstrated_edge_is_a_valid_candidate_of_its_node(preconditions):
    for nodes, edges, _ in EPISODES:
        for node, edge in zip(nodes, edges):
            tokens, valid = _candidates(
                DRAWER, jnp.asarray(_tokens(node, text.NODE_LEN)), preconditions
            )
            words = {text.to_words(t) for t, v in zip(np.asarray(tokens), np.asarray(valid)) if v}
            assert f"<edge> {edge} </edge>" in words, (edge, node)


def test_preconditions_need_an_empty_gripper_to_take_and_the_object_to_set_down():
    tokens, valid = _candidates(DRAWER, jnp.asarray(_tokens(HOLDING, text.NODE_LEN)), True)
    words = {text.to_words(t) for t, v in zip(np.asarray(tokens), np.asarray(valid)) if v}
    assert words == {
        "<edge> place spam table </edge>",
        "<edge> put spam drawer centre </edge>",
        "<edge> put spam drawer beside </edge>",
        "<edge> push spam </edge>",
        "<edge> push box </edge>",
        "<edge> close drawer </edge>",
        "<edge> <done> </edge>",
    }


@jax.jit
def _teacher_forced(params, root, path, edges):
    """Masked log-probability of each edge int[J, E] after the path, from one full forward
    pass over history + edge (no cache, no beam)."""
    j, e = edges.shape
    body = D.path_body(path)
    seq = jnp.concatenate([jnp.repeat(body, j, 0), edges], 1)
    tile = lambda x: jnp.broadcast_to(x, (j,) + x.shape)
    full = M.apply_model(params, CFG, tile(root.instruction), tile(root.state), seq)
    last = jnp.max(jnp.where(body[0] != text.PAD, jnp.arange(body.shape[1]), -1))
    t = body.shape[1]
    # token i of the edge is chosen from the logits of the slot before it
    logits = jnp.concatenate([full.logits[:, last][:, None], full.logits[:, t : t + e - 1]], 1)
    cands, cvalid = D.edge_candidates(DRAWER, path.nodes[0, 0])
    allowed = D.prefix_allowed(jnp.repeat(cands[None], j, 0), jnp.repeat(cvalid[None], j, 0))
    ok = jnp.stack([allowed(edges, i) for i in range(e)], 1)
    lp = D.masked_log_softmax(logits, ok)
    return jnp.take_along_axis(lp, edges[..., None], -1)[..., 0].sum(-1)


def test_proposal_log_probabilities_match_teacher_forced_scoring():
    root, path = _problem(N0)
    tokens, prob, done, valid, _ = _propose["drawer"](model_params(), root, path)
    assert bool(valid[0].all())  # the root has more than J valid edges
    want = _teacher_forced(model_params(), root, path, tokens[0])
    np.testing.assert_allclose(np.log(prob[0]), want, atol=1e-4)
    assert np.all(np.diff(np.asarray(prob[0])) <= 0)  # best first
    np.testing.assert_array_equal(done[0], tokens[0, :, 1] == text.DONE_TOKEN)
    assert len({tuple(np.asarray(t)) for t in tokens[0]}) == J  # distinct edges


def test_a_path_is_read_through_the_model_context_and_one_past_it_is_flagged():
    """fit_context moves a fixed-slot body's visible tokens into the model's context: the
    heads there are the fixed slots' heads; a history longer than the context takes no
    proposal, predicts a failure and is worth 0."""
    root, _ = _problem(N0)
    words = (N0, "<edge> pick box </edge>", PUSHED, "<edge> pick spam </edge>", HOLDING)
    nodes = jnp.asarray(np.stack([_tokens(w, text.NODE_LEN) for w in words[::2]]))[None]
    edges = jnp.asarray(np.stack([_tokens(w, text.EDGE_LEN) for w in words[1::2]]))[None]
    path = Path(nodes, edges, jnp.array([2]), jnp.arange(3)[None])
    body = D.path_body(path)  # 3 node slots: 330 > CFG.max_len
    fit, where, overflow = D.fit_context(CFG, body)
    at = np.flatnonzero(np.asarray(body[0]) != text.PAD)
    assert fit.shape == (1, CFG.max_len) and not bool(overflow[0])
    np.testing.assert_array_equal(np.asarray(fit[0, : len(at)]), np.asarray(body[0, at]))
    np.testing.assert_array_equal(np.asarray(where[0, at]), np.arange(len(at)))
    heads = jax.jit(lambda p, b: M.apply_model(p, CFG, root.instruction[None], root.state[None], b))
    for a, b in zip(
        jax.tree.leaves(heads(model_params(), body)), jax.tree.leaves(heads(model_params(), fit))
    ):
        np.testing.assert_allclose(np.asarray(a)[0, at], np.asarray(b)[0, : len(at)], atol=1e-5)

    short = dataclasses.replace(CFG, max_len=len(at) - 1)
    models = D.search_models(short, DRAWER, J)
    assert bool(D.fit_context(short, body)[2][0])
    valid, failure, value = jax.jit(
        lambda p: (
            models.propose(p, None, root, path)[3],
            models.predict(p, root, path, edges[:, 0])[1],
            models.value(p, root, path),
        )
    )(model_params())
    assert not bool(valid.any()) and bool(failure[0]) and float(value[0]) == 0.0


def test_proposals_below_the_support_threshold_are_invalid_but_the_best():
    root, path = _problem(N0)
    prob = _propose["drawer"](model_params(), root, path)[1]
    prob = np.asarray(prob[0])
    between, above_all = (prob[1] + prob[2]) / 2, (1 + prob[0]) / 2
    for threshold, want in ((between, [1, 1, 0, 0]), (above_all, [1, 0, 0, 0])):
        m = D.search_models(CFG, DRAWER, J, min_edge_prob=float(threshold))
        _, p, _, valid, _ = jax.jit(lambda p, r, pa, m=m: m.propose(p, None, r, pa))(
            model_params(), root, path
        )
        np.testing.assert_array_equal(valid[0], np.array(want, bool))
        np.testing.assert_allclose(p[0], np.where(want, prob, 0.0), rtol=1e-6)
    with pytest.raises(ValueError, match="min_edge_prob=1.0"):
        D.search_models(CFG, DRAWER, J, min_edge_prob=1.0)


def _node_words(task, present, held, boxes):
    head = f"<node> gripper x3 y3 {'closed' if held else 'open'} held {held or 'none'}"
    objects = " ".join(
        f"{c} white little x{b} y{b} x{b + 1} y{b + 1}"
        for c, b in sorted(zip(present, boxes), key=lambda cb: task.classes.index(cb[0]))
    )
    rel = f"gripper holding {held}" if held else ""
    return f"{head} {objects} <sep> {rel} </node>"


@st.composite
def _nodes(draw):
    task = draw(st.sampled_from([DRAWER, PLUG]))
    present = draw(st.lists(st.sampled_from(task.classes), unique=True, max_size=6))
    graspable = [c for c in present if c in task.graspable]
    held = draw(st.sampled_from([None] + graspable))
    boxes = draw(st.lists(st.integers(0, 14), min_size=len(present), max_size=len(present)))
    return task, _node_words(task, present, held, boxes), held, draw(st.integers(0, 2**16))


@settings(max_examples=12, deadline=None)
@given(_nodes())
def test_constrained_decoding_never_names_an_object_absent_from_the_node(case):
    task, words, held, seed = case
    params = _init(jax.random.key(seed), CFG)
    root, path = _problem(words)
    tokens, prob, done, valid, _ = _propose[task.name](params, root, path)
    graph = text.parse_node(root.node)
    n_valid = int(np.asarray(_candidates(task, root.node)[1]).sum())
    assert int(valid.sum()) == min(J, n_valid)  # a beam as wide as the grammar misses none
    for j in np.nonzero(np.asarray(valid[0]))[0]:
        verb, obj, _ = text.parse_edge(tokens[0, j], task, graph)  # raises if absent
        if verb != text.DONE:
            edge_words = text.to_words(tokens[0, j]).split()
            # every object the edge names (its object, an insert's socket, a put's drawer)
            assert {w for w in edge_words if w in G.CLASSES} <= set(words.split())
            if task.verbs[0][0] in ("grasp", "pick") and verb == task.verb_ids[0]:
                assert edge_words[2] != held


def test_greedy_node_decoding_over_the_cache_matches_full_forward_passes():
    root, path = _problem(N0)
    edge = jnp.asarray(_tokens("<edge> push box </edge>", text.EDGE_LEN))[None]
    body = D.path_body(path, edge)
    args = (root.instruction[None], root.state[None])
    out = jax.jit(lambda b: D.decode_node(model_params(), CFG, *args, b))(body)
    node, value, failure = out.node, out.value, out.failure
    # Reference: append one token at a time and re-run everything (pads are invisible,
    # so a row padded to full length reads the same at its last visible token).
    seq = jnp.concatenate([body, jnp.zeros((1, text.NODE_LEN), jnp.int32)], 1)
    forward = jax.jit(lambda s: M.apply_model(model_params(), CFG, *args, s))
    t, grammar, want = body.shape[1], D.node_grammar(1), []
    for i in range(text.NODE_LEN):
        heads = forward(seq)
        last = int(np.nonzero(np.asarray(seq[0]))[0].max())
        ok = _grammar_allowed(grammar)
        tok = int(jnp.argmax(jnp.where(ok, heads.logits[:, last], -jnp.inf)))
        seq = seq.at[0, t + i].set(tok)
        want.append(tok)
        grammar = _grammar_step(grammar, jnp.array([tok]))
        if tok == text.END_NODE:  # the grammar allows only <pad> after it
            break
    assert want[0] == text.NODE and want[-1] == text.END_NODE
    np.testing.assert_array_equal(node[0, : len(want)], want)
    assert not np.asarray(node[0, len(want) :]).any()  # <pad>
    heads = forward(seq)
    np.testing.assert_allclose(value[0], heads.value[0, t + len(want) - 1], atol=1e-6)
    edge_end = int(np.nonzero(np.asarray(body[0]) == text.END_EDGE)[0].max())
    np.testing.assert_allclose(failure[0], heads.failure[0, edge_end], atol=1e-5)  # the edge's


def test_speculative_node_decoding_gives_the_greedy_node():
    """Drafts the greedy node itself (every guess kept: a block of tokens a call), the
    parent (some kept) and a shifted, corrupted node (few kept)."""
    rows = [_problem(words) for words in (N0, PUSHED, HOLDING)]
    edge = jnp.asarray(_tokens("<edge> push box </edge>", text.EDGE_LEN))[None]
    body = jnp.concatenate([D.path_body(path, edge) for _, path in rows])
    args = (
        jnp.stack([root.instruction for root, _ in rows]),
        jnp.stack([root.state for root, _ in rows]),
        body,
    )
    greedy = jax.jit(lambda *a: D.decode_node(model_params(), CFG, *a))
    drafted = jax.jit(lambda *a: D.decode_node(model_params(), CFG, *a, block=4))
    want = jax.tree.map(np.asarray, greedy(*args))
    node = want.node
    corrupted = np.roll(np.where(np.arange(text.NODE_LEN) % 5 == 0, text.NODE, node[2]), 1)
    parent = np.asarray(rows[1][0].node)
    for draft in (node, np.stack([node[0], parent, corrupted])):
        got = drafted(*args, jnp.asarray(draft))
        np.testing.assert_array_equal(got.node, node)
        np.testing.assert_allclose(got.value, want.value, atol=1e-6)
        np.testing.assert_array_equal(got.failure, want.failure)
    length = 1 + max(list(row).index(text.END_NODE) for row in node)
    assert int(want.calls) == length
    assert int(drafted(*args, jnp.asarray(node)).calls) == -(-length // 4)
    with pytest.raises(ValueError, match="draft has shape"):
        D.decode_node(model_params(), CFG, *args, jnp.asarray(node[:, :10]))


_grammar_step = jax.jit(D.node_grammar_step)
_grammar_allowed = jax.jit(D.node_allowed)


@pytest.mark.parametrize("words", [N0, PUSHED, HOLDING, PUT, CLOSED, BLOCKED, FAILED])
def test_the_node_grammar_allows_every_token_of_real_nodes(words):
    tokens = _tokens(words, text.NODE_LEN)
    g = D.node_grammar(1)
    for i, tok in enumerate(tokens):
        assert bool(_grammar_allowed(g)[0, tok]), (i, text.to_words(tokens[: i + 1]))
        g = _grammar_step(g, jnp.array([tok]))
    assert int(g.phase[0]) == D._ENDED


# Reasons a node may still fail to parse: what the grammar leaves to the model (argument
# kinds). A relation of an object to itself or a repeated one never gets through.
_SEMANTIC = (
    "held object not in the node",
    "not graspable",
    "takes a socket",
    "is a state of the drawer",
    "held with the gripper open",
    "a held object without its relation",
)


def test_grammar_decoding_of_random_logits_gives_the_node_layout():
    """Tokens drawn by argmax of random logits under the grammar mask, as decode_node
    draws them: the strings fail to parse only for reasons the grammar leaves open."""
    n = 64
    logits = jax.random.normal(jax.random.key(5), (text.NODE_LEN, n, text.VOCAB_SIZE))
    g, out = D.node_grammar(n), []
    for i in range(text.NODE_LEN):
        tok = jnp.argmax(jnp.where(_grammar_allowed(g), logits[i], -jnp.inf), -1)
        out.append(tok)
        g = _grammar_step(g, tok.astype(jnp.int32))
    assert bool(jnp.all(g.phase == D._ENDED))
    parsed = relations = 0
    for row in np.stack(out, 1):
        relations += " <sep> </node>" not in text.to_words(row)
        try:
            text.parse_node(row)
            parsed += 1
        except ValueError as e:
            assert any(r in str(e) for r in _SEMANTIC), str(e)
    assert parsed < n  # random argument kinds are often wrong: the check above had cases
    assert relations > n // 2  # and most strings had relations to order


def test_a_leaf_is_worth_its_v_or_p_done_times_the_survival_of_its_edges():
    root, path = _problem(N0)
    push = jnp.asarray(_tokens("<edge> push box </edge>", text.EDGE_LEN))
    done = jnp.asarray(_tokens("<edge> <done> </edge>", text.EDGE_LEN))
    n0 = path.nodes[0, 0]

    def extend(p, edge):  # the leaf after `edge` (the node stays N0: any node will do)
        k = int(p.length[0])
        return dataclasses.replace(
            p,
            nodes=p.nodes.at[0, k + 1].set(n0),
            edges=p.edges.at[0, k].set(edge),
            length=p.length + 1,
        )

    pushed = extend(path, push)
    leaves = [path, extend(path, done), pushed, extend(pushed, done)]
    v = jax.jit(_MODELS["drawer"].value)(
        model_params(), root, jax.tree.map(lambda *a: jnp.concatenate(a), *leaves)
    )
    # by hand: one causal forward over n_0 <edge> push box </edge> n_1 <edge> <done> </edge>
    body = jnp.concatenate([n0, push, n0, done])[None]
    compacted = M.compact(body, body.shape[1])[0]
    heads = _forward(model_params(), root.instruction[None], root.state[None], compacted)
    words = text.to_words(np.asarray(compacted[0])).split()
    n0_end, n1_end = [i for i, w in enumerate(words) if w == "</node>"]
    push_end = words.index("</edge>")
    assert n0_end < push_end < n1_end and words[n1_end + 1] == "<edge>"
    p_done = lambda end: jax.nn.softmax(heads.logits[0, end + 1])[text.DONE_TOKEN]
    survival = 1.0 - jax.nn.sigmoid(heads.failure[0, push_end])
    assert 0.1 < survival < 0.9  # an untrained head: the product is visible
    want = [
        heads.value[0, n0_end],
        p_done(n0_end),
        survival * heads.value[0, n1_end],
        survival * p_done(n1_end),
    ]
    np.testing.assert_allclose(v, np.array(want), rtol=1e-5)


@functools.cache
def _four_children():
    """Children of two leaves (the root, a pushed leaf) by a push and by `<done>`, in one
    compile for the two tests below: propose on the leaves, predict after its prefill and
    value on the children, with the leaves' whole path slots and with their bound
    (`Path.max_length` = 1, as an unrolled search's round gives it); beside them one-token
    greedy decoding after a prefill of each child's history, and predict on its own."""
    root, path = _problem(N0)
    push = jnp.asarray(_tokens("<edge> push box </edge>", text.EDGE_LEN))
    done = jnp.asarray(_tokens("<edge> <done> </edge>", text.EDGE_LEN))
    pushed = extend_paths(path, push[None], path.nodes[:, 0], jnp.array([1]))
    leaves = jax.tree.map(lambda *a: jnp.concatenate(a), path, pushed)
    leaf = jnp.array([0, 0, 1, 1])
    edges = jnp.stack([push, done, push, done])
    parents = jax.tree.map(lambda x: x[leaf], leaves)
    models = _MODELS["drawer"]

    def children(params, leaves):
        proposed = models.propose(params, None, root, leaves)
        parents = jax.tree.map(lambda x: x[leaf], leaves)
        shared = models.predict(params, root, parents, edges, proposed[4], leaf)
        child = extend_paths(parents, edges, shared[0], jnp.arange(4) + 2)
        assert child.max_length == (None if leaves.max_length is None else 2)
        return proposed, shared, models.value(params, root, child)

    @jax.jit
    def run(params):
        rows = lambda x: jnp.broadcast_to(x, (4, x.shape[-1]))
        body = D.path_body(parents, edges)
        greedy = D.decode_node(params, CFG, rows(root.instruction), rows(root.state), body)
        return (
            children(params, leaves),
            children(params, dataclasses.replace(leaves, max_length=1)),
            greedy.node,
            models.predict(params, root, parents, edges),
        )

    return path, run(model_params())


def test_predict_gives_greedy_nodes_and_the_values_value_gives_after_proposes_prefill():
    """Predict after propose's prefill of the leaves (each child's edge fed after its leaf's
    cached path) gives the node that one-token greedy decoding after a prefill of the whole
    history gives (after `<done>`, the parent), the value that `value` gives the extended
    path (through the search's own `extend_paths`), and what predict gives on its own."""
    path, ((_, (node, failure, value), want), _, greedy, alone) = _four_children()
    np.testing.assert_array_equal(node[::2], greedy[::2])
    np.testing.assert_array_equal(node[1::2], np.asarray(path.nodes[:, 0]).repeat(2, 0))
    assert np.ptp(np.asarray(want)) > 1e-3  # four different leaves
    np.testing.assert_allclose(value, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(node, alone[0])
    np.testing.assert_array_equal(failure, alone[1])
    np.testing.assert_allclose(value, alone[2], rtol=1e-5, atol=1e-6)


def test_a_path_bound_changes_what_the_models_read_not_what_they_give():
    """Leaves whose bound drops their empty slots: propose, predict after its prefill and
    value of the children give what they give on the whole slots, which the context
    compacts (330 > CFG.max_len), from a shorter prefill."""
    _, (whole, bounded, _, _) = _four_children()
    slots = lambda out: out[0][4].state.keys.shape[1]
    assert slots(bounded) < slots(whole)
    for want, got in zip(jax.tree.leaves(whole[1:]), jax.tree.leaves(bounded[1:])):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    for want, got in zip(whole[0][:4], bounded[0][:4]):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------- search


@pytest.mark.slow
def test_search_plans_with_the_model_adapters():
    # the failure head's bias far below zero: no child is a predicted failure, so the plan
    # leaves the root whatever the untrained value says
    params = model_params()
    params = {**params, "failure": {**params["failure"], "b": params["failure"]["b"] - 30.0}}
    models = dataclasses.replace(_MODELS["drawer"], params=params)
    cfg = SearchConfig(
        iterations=2,
        frontier=1,
        width=2,
        node_len=text.NODE_LEN,
        edge_len=text.EDGE_LEN,
        proposals=J,
        max_depth=DEPTH,
    )
    root, _ = _problem(N0)
    plan, tree = jax.jit(search, static_argnames="cfg")(models, root, jax.random.key(0), cfg)
    assert int(tree.cursor) >= 2
    node = text.parse_node(root.node)
    children = np.flatnonzero(np.asarray(tree.valid) & (np.asarray(tree.parent) == 0))
    assert len(children) >= 1
    for child in children:  # every edge proposed at the root is valid there
        text.parse_edge(np.asarray(tree.edge_tokens)[child], DRAWER, node)
    assert not np.asarray(tree.failure)[children].any()
    assert int(plan.length) >= 1 and int(plan.node_ids[1]) in children
    text.parse_edge(np.asarray(plan.edges)[0], DRAWER, node)
    np.testing.assert_array_equal(np.asarray(plan.nodes)[0], np.asarray(root.node))
    assert 0.0 <= float(plan.value) <= 1.0


# ----------------------------------------------------------------------------- variants


def test_variants_map_to_their_data_and_search():
    base = SearchConfig(iterations=4, frontier=2, width=3, node_len=8, edge_len=4)
    assert variants.search_config("full", base).variant == "full"
    assert variants.search_config("tree", base).variant == "tree"
    chain = variants.search_config("chain", base)
    assert (chain.variant, chain.frontier, chain.width) == ("chain", 1, 1)
    assert chain.proposals == 3  # the base's beam: one beam would be token-greedy
    wide = dataclasses.replace(base, proposals=5)
    assert variants.search_config("chain", wide).proposals == 5
    success = np.array([True, False, True, False])
    np.testing.assert_array_equal(variants.select_episodes("full", success, [0, 1, 3]), [0, 1, 3])
    np.testing.assert_array_equal(variants.select_episodes("tree", success, [0, 1, 3]), [0])
    assert variants.loss_config("chain").value_weight == 0.0
    assert variants.loss_config("full").value_weight > 0.0
    # Tree and Chain train one model (eval.system2 reports a run of either as both)
    assert variants.loss_config("tree") == variants.loss_config("chain")
    np.testing.assert_array_equal(
        variants.select_episodes("tree", success, [0, 1, 2]),
        variants.select_episodes("chain", success, [0, 1, 2]),
    )
    with pytest.raises(ValueError, match="unknown System 2 variant 'bush'"):
        variants.variant("bush")


# ----------------------------------------------------------------------------- training


def _data():
    train = _table(EPISODES * 2)
    val = _table(EPISODES[:2], s0_seed=1)
    stats = {"mean": jnp.zeros(DRAWER.obs_dim), "std": jnp.ones(DRAWER.obs_dim)}
    return T.Data(train, val, stats, digest="synthetic", source="synthetic drawer table")


def test_rows_at_follows_the_shuffled_batches_of_datasets():
    key = jax.random.key(3)
    want = list(datasets.batches(10, 3, key, epochs=2))
    got = [T.rows_at(s, 10, 3, key) for s in range(6)]
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)


def test_bucketed_steps_draw_from_every_bucket_and_take_each_row_at_most_once_an_epoch():
    lengths = np.array([2, 3, 5, 5, 6, 8, 9, 9, 1, 4, 7, 6, 5, 2])
    buckets = (3, 6, 9)
    members = T.bucket_members(lengths, buckets)  # 4, 6 and 4 rows
    counts, _ = T.bucket_counts([len(m) for m in members], 5)
    assert counts.tolist() == [2, 2, 1]  # quotas 1.43, 2.14, 1.43: the first remainder wins
    key = jax.random.key(4)
    per_epoch = [len(m) // n for m, n in zip(members, counts)]
    seen = [dict() for _ in members]  # bucket -> {epoch: rows}
    for step in range(2 * max(per_epoch)):
        parts = T.bucketed_rows_at(step, members, counts, key)
        for b, rows in enumerate(parts):
            rows = np.asarray(rows)
            assert len(rows) == counts[b] and set(rows) <= set(members[b])
            assert np.all(lengths[rows] <= buckets[b])
            assert b == 0 or lengths[rows].min() > buckets[b - 1]
            seen[b].setdefault(step // per_epoch[b], []).extend(rows.tolist())
    for b in range(len(members)):
        for rows in seen[b].values():
            assert len(rows) == len(set(rows))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(1, 500), min_size=1, max_size=6), st.integers(0, 40))
def test_bucket_weights_make_every_row_weigh_alike_whatever_the_rounding(sizes, extra):
    batch = len(sizes) + extra
    counts, weights = T.bucket_counts(sizes, batch)
    assert counts.sum() == batch and counts.min() >= 1
    share = counts * weights  # a bucket's weight per step, divided by its rows: equal
    np.testing.assert_allclose(share / np.asarray(sizes), batch / sum(sizes), rtol=1e-9)


def test_bucket_counts_refuse_a_batch_smaller_than_the_buckets():
    with pytest.raises(ValueError, match="batch size 2 is smaller than the 3 non-empty"):
        T.bucket_counts([5, 1, 7], 2)


def test_a_step_over_several_buckets_has_the_loss_of_its_rows_as_one_batch():
    # Each part runs at its own length; the sums behind the means add up, so the step's
    # loss is that of one batch of all its rows with their weights.
    last = np.asarray(_last_tuples(TABLE))
    lengths = Lo.history_lengths(TABLE)[last]
    order = np.argsort(lengths)
    short, long = last[order[: len(order) // 2]], last[order[len(order) // 2 :]]
    w_short, w_long = jnp.full(len(short), 0.7), jnp.full(len(long), 1.6)
    cfg = dataclasses.replace(TRAIN, model=CFG)
    target = jax.tree.map(lambda x: 0.9 * x, model_params())
    parts = ((jnp.asarray(short), w_short), (jnp.asarray(long), w_long))
    bounds = (int(lengths[order[len(order) // 2 - 1]]), CFG.max_len)
    loss = jax.jit(T._loss, static_argnums=(5, 6))  # op by op it compiles hundreds of programs
    split = loss(model_params(), target, TABLE, parts, None, cfg, bounds)
    one = ((jnp.concatenate([parts[0][0], parts[1][0]]), jnp.concatenate([w_short, w_long])),)
    whole = loss(model_params(), target, TABLE, one, None, cfg, (CFG.max_len,))
    for name in ("loss", "lm", "value", "failure", "v_mean", "y_mean", "tokens"):
        assert float(split[1][name]) == pytest.approx(float(whole[1][name]), rel=1e-5), name


def test_a_row_longer_than_every_bucket_is_refused():
    with pytest.raises(ValueError, match="9 tokens exceeds the largest length bucket 8"):
        T.bucket_members(np.array([3, 9]), (4, 8))


def test_bucketed_training_resumes_to_the_parameters_of_an_uninterrupted_run(tmp_path):
    lengths = Lo.history_lengths(_data().train)
    cfg = dataclasses.replace(
        TRAIN, length_buckets=(int(np.median(lengths)), int(lengths.max())), batch_size=2
    )
    full = T.train(cfg, _data(), tmp_path / "a", progress=None)
    T.train(cfg, _data(), tmp_path / "b", progress=None, stop_at=3)
    T.train(cfg, _data(), tmp_path / "b", resume=True, progress=None)
    a, _ = T.load(tmp_path / "a" / T.CHECKPOINT, cfg)
    b, _ = T.load(tmp_path / "b" / T.CHECKPOINT, cfg)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert full["train"][-1]["step"] == cfg.steps


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    metrics = T.train(TRAIN, _data(), out, progress=None)
    return out, metrics


def test_training_resumes_to_the_parameters_of_an_uninterrupted_run(uninterrupted, tmp_path):
    full_dir, metrics = uninterrupted
    T.train(TRAIN, _data(), tmp_path, progress=None, stop_at=3)
    stopped, _ = T.load(tmp_path / T.CHECKPOINT, TRAIN)
    assert int(stopped.step) == 3
    T.train(TRAIN, _data(), tmp_path, resume=True, progress=None)
    a, _ = T.load(full_dir / T.CHECKPOINT, TRAIN)
    b, _ = T.load(tmp_path / T.CHECKPOINT, TRAIN)
    assert int(a.step) == int(b.step) == TRAIN.steps
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    # and the run moved: the parameters are not the initial ones
    init = T.init_train_state(jax.random.fold_in(jax.random.key(TRAIN.seed), 0), TRAIN)
    assert not np.array_equal(init.params["value"]["w"], a.params["value"]["w"])
    assert [r["step"] for r in metrics["train"]] == [2, 4, 6]
    assert [r["step"] for r in metrics["val"]] == [3, 6]
    resumed = json.loads((tmp_path / T.METRICS).read_text())
    assert [r["step"] for r in resumed["train"]] == [2, 4, 6]  # stopping logs no extra row
    assert [r["step"] for r in resumed["val"]] == [3, 6]


def test_steps_with_non_finite_gradients_are_skipped_and_counted(tmp_path):
    # One training episode's s0 is NaN: every batch holding it has a NaN loss, and only
    # those steps are skipped. The run ends with finite weights, each metrics row
    # counting the steps skipped so far, as found from the batches themselves.
    data = _data()
    poisoned = 1
    s0 = data.train.s0.at[poisoned].set(jnp.nan)
    data = dataclasses.replace(data, train=dataclasses.replace(data.train, s0=s0))
    metrics = T.train(TRAIN, data, tmp_path, progress=None)
    pool = T.sample_rows(data.train, TRAIN)
    key = jax.random.fold_in(jax.random.key(TRAIN.seed), 2)  # train's batch key
    episodes = np.asarray(data.train.episode)
    bad = [
        poisoned in episodes[pool[np.asarray(T.rows_at(s, len(pool), TRAIN.batch_size, key))]]
        for s in range(TRAIN.steps)
    ]
    assert 0 < sum(bad) < TRAIN.steps
    want = [sum(bad[: r["step"]]) for r in metrics["train"]]
    assert [r["skipped_steps"] for r in metrics["train"]] == want
    state, _ = T.load(tmp_path / T.CHECKPOINT, TRAIN)
    assert int(state.step) - int(state.opt.count) == sum(bad)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state))


def test_a_run_whose_every_step_is_non_finite_stops_keeping_its_last_checkpoint(
    monkeypatch, tmp_path
):
    # zero s0 std: every loss is NaN. The run stops once its rows have seen DIVERGED_AFTER
    # skipped steps in a row; the checkpoint of step 2 (save_every) is finite and kept
    monkeypatch.setattr(T, "DIVERGED_AFTER", 4)
    data = dataclasses.replace(_data(), stats={**_data().stats, "std": jnp.zeros(DRAWER.obs_dim)})
    match = f"steps 1-4 all had non-finite gradients.*{tmp_path / T.CHECKPOINT} keeps step 2"
    with pytest.raises(T.TrainingDiverged, match=match):
        T.train(TRAIN, data, tmp_path, progress=None)
    rows = json.loads((tmp_path / T.METRICS).read_text())["train"]
    assert [(r["step"], r["skipped_steps"]) for r in rows] == [(2, 2)]
    state, _ = T.load(tmp_path / T.CHECKPOINT, TRAIN)
    init = T.init_train_state(jax.random.fold_in(jax.random.key(TRAIN.seed), 0), TRAIN)
    assert int(state.step) == 2 and int(state.opt.count) == 0
    for x, y in zip(jax.tree.leaves(state.params), jax.tree.leaves(init.params)):
        np.testing.assert_array_equal(x, y)


def test_an_interrupt_during_validation_loses_no_metrics_row(uninterrupted, monkeypatch, tmp_path):
    """Ctrl-C lands where the host waits: in a validation, or reading a step's loss. The
    checkpoint then holds the last step whose rows were written, and resuming makes the
    rest, so the run ends with every row an uninterrupted one has."""
    validation = T.validation

    def interrupted(state, *args):
        if int(state.step) == 3:
            raise KeyboardInterrupt
        return validation(state, *args)

    monkeypatch.setattr(T, "validation", interrupted)
    with pytest.raises(KeyboardInterrupt):
        T.train(TRAIN, _data(), tmp_path, progress=None)
    assert int(T.load(tmp_path / T.CHECKPOINT, TRAIN)[0].step) == 2
    monkeypatch.setattr(T, "validation", validation)
    metrics = T.train(TRAIN, _data(), tmp_path, resume=True, progress=None)
    assert [r["step"] for r in metrics["train"]] == [2, 4, 6]
    assert [r["step"] for r in metrics["val"]] == [3, 6]
    full = uninterrupted[1]
    assert metrics["val"][0]["loss"] == pytest.approx(full["val"][0]["loss"], rel=1e-6)


def test_a_corrupt_checkpoint_names_the_file(uninterrupted, tmp_path):
    src = uninterrupted[0] / T.CHECKPOINT
    bad = tmp_path / T.CHECKPOINT
    raw = bytearray(src.read_bytes())
    raw[-10] ^= 0xFF
    bad.write_bytes(bytes(raw))
    with pytest.raises(checkpoint.CheckpointError, match=str(bad)):
        T.load(bad, TRAIN)
    bad.write_bytes(bytes(raw[:100]))
    with pytest.raises(checkpoint.CheckpointError, match="truncated"):
        T.load(bad, TRAIN)


def test_a_checkpoint_of_another_config_names_the_file_and_the_difference(uninterrupted):
    path = uninterrupted[0] / T.CHECKPOINT
    other = dataclasses.replace(TRAIN, model=dataclasses.replace(CFG, d_ff=48))
    with pytest.raises(checkpoint.CheckpointError, match=f"{path}.*params/"):
        T.load(path, other)
    lr = dataclasses.replace(TRAIN, lr=1e-3)
    with pytest.raises(checkpoint.CheckpointError, match="lr: checkpoint 0.0003, requested 0.001"):
        T.load(path, lr)


def test_a_resume_on_other_data_is_refused_even_without_the_metrics_file(uninterrupted, tmp_path):
    shutil.copy(uninterrupted[0] / T.CHECKPOINT, tmp_path / T.CHECKPOINT)  # no metrics.json
    other = dataclasses.replace(_data(), digest="another dataset")
    with pytest.raises(checkpoint.CheckpointError, match="another dataset or split"):
        T.train(TRAIN, other, tmp_path, resume=True, progress=None)


def test_an_evaluation_refuses_a_run_trained_on_other_data(uninterrupted, monkeypatch):
    """eval.system2 holds out the run's own validation episodes only if the dataset it is
    given is the one the run split: same shards, same episodes (`training.data_digest`)."""
    from eval import system2 as E

    monkeypatch.setattr(T, "data_digest", lambda ds, cfg: "synthetic")  # _data()'s digest
    assert E.load_run(uninterrupted[0], seen="the training set")[0] == TRAIN
    monkeypatch.setattr(T, "data_digest", lambda ds, cfg: "the set, appended to since")
    with pytest.raises(checkpoint.CheckpointError, match="another dataset or split"):
        E.load_run(uninterrupted[0], seen="the training set")


def test_validation_is_the_mean_over_the_whole_set_whatever_the_batch_size():
    """Sums over every batch reduced once: per token and per tuple over the set, not a
    mean of batch means (which would weigh a short last batch's tokens more)."""
    state = T.init_train_state(jax.random.key(0), TRAIN)
    table = _data().val
    whole = T.validation(state, table, None, TRAIN)
    smaller = T.validation(state, table, None, dataclasses.replace(TRAIN, batch_size=1))
    for name in ("loss", "lm", "value", "v_mean", "tokens"):
        assert smaller[name] == pytest.approx(whole[name], rel=1e-5), name


def test_a_fresh_run_refuses_to_overwrite_a_checkpoint(uninterrupted):
    with pytest.raises(checkpoint.CheckpointError, match="exists"):
        T.train(TRAIN, _data(), uninterrupted[0], progress=None)


def test_training_checks_the_context_against_the_data():
    short = dataclasses.replace(TRAIN, model=dataclasses.replace(CFG, max_len=120))
    with pytest.raises(ValueError, match="synthetic drawer table: an episode's history holds"):
        T.check_data(_data(), short)


@pytest.mark.parametrize(
    "args, names",
    [
        (["--tau", "1.5"], ["--tau", "1.5", "(0, 1)"]),
        (["--gamma", "0"], ["gamma=0.0", "(0, 1]"]),
        (["--td-lambda", "1.5"], ["td_lambda=1.5", "[0, 1]"]),
        (["--td-lambda", "0.5", "--rows", "tuple"], ["td_lambda=0.5", "whole-episode rows"]),
        (["--variant", "bush"], ["--variant", "'bush'", "full", "chain"]),
        (["--steps", "0"], ["--steps", "1 or more"]),
        (["--resume"], ["--resume", "checkpoint.safetensors does not exist"]),
        ([], ["--data", "no manifest.json"]),
    ],
)
def test_train_system2_refuses_bad_arguments_in_one_line(tmp_path, capsys, args, names):
    out = tmp_path / "run"
    code = cli.main(["train-system2", "--data", str(tmp_path / "none"), "--out", str(out), *args])
    err = capsys.readouterr().err.strip()
    assert code == cli.EXIT_USAGE and len(err.splitlines()) == 1, err
    for name in names:
        assert name in err, (name, err)
    assert not out.exists()


@pytest.mark.slow
def test_training_fits_the_synthetic_table(tmp_path):
    cfg = dataclasses.replace(TRAIN, steps=150, lr=3e-3, warmup=10, eval_every=150)
    metrics = T.train(cfg, _data(), tmp_path, progress=None)
    first, last = metrics["train"][0], metrics["train"][-1]
    assert last["lm"] < 0.5 * first["lm"], (first["lm"], last["lm"])
    assert last["failure"] < first["failure"]
