"""System 2 tree search: whole trees against a plain-Python reference, invariants, variants.

Two kinds of synthetic models:
- hash models: deterministic functions of the node / edge tokens they are shown (hashes
  of the whole path for proposals and values), written once for numpy and jax.numpy so
  the reference and the search see bit-identical inputs. Values and probabilities are
  dyadic rationals, so float32 sums are exact in any order.
- table models: an explicit finite tree per problem (children, edge probabilities,
  values, terminal and failure flags) carried in `root.state`, for problems whose best
  path is known.

Compiles are expensive on this CPU, so every jitted search is built once per module.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_mcts import reference_search

from vinejax.system2 import (
    SearchConfig,
    SearchModels,
    SearchRoot,
    dfs_search,
    q_values,
    search,
    search_batch,
)
from vinejax.system2.search import _preorder_keys, dfs_config
from vinejax.system2.tree import extend_paths

NODE_LEN, EDGE_LEN, VOCAB = 4, 3, 61
PROBLEMS = 6

run = jax.jit(search_batch, static_argnames=("cfg", "dfs"))

# ----------------------------------------------------------------------------- hash models


def _mix(x, xp):
    x = x ^ (x >> 16)
    x = x * xp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * xp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _hash(xp, seed, *arrays):
    """uint32[n] hash of int arrays [n, ...], each flattened per row."""
    h = xp.zeros(arrays[0].shape[0], xp.uint32) + seed
    for a in arrays:
        a = a.reshape(a.shape[0], -1).astype(xp.uint32)
        for t in range(a.shape[1]):
            h = _mix(h ^ (a[:, t] + xp.uint32(0x9E3779B9)), xp)
    return h


def _last_node(xp, path):
    idx = path.length.astype(xp.int32)[:, None, None]
    return xp.take_along_axis(path.nodes, idx, axis=1)[:, 0]


@dataclasses.dataclass(frozen=True)
class HashModels:
    """Salts come from params (uint32[3]), so new models need no new compile."""

    proposals: int
    grid: int = 1024  # probabilities and values are multiples of 1 / grid
    done_every: int = 5  # about 1 / done_every proposals are `<done>`; 0: never
    fail_every: int = 6  # about 1 / fail_every predicted nodes are failures; 0: never
    invalid_every: int = 0  # about 1 / invalid_every proposals are invalid; 0: no mask

    def propose(self, xp, salt, path):
        h = _hash(xp, salt[0], _last_node(xp, path), path.edges, path.length[:, None])
        j = xp.arange(self.proposals, dtype=xp.uint32)
        hj = _mix(h[:, None] ^ (j * xp.uint32(0x27D4EB2F) + xp.uint32(1)), xp)  # [n, P]
        edges = xp.stack(
            [(_mix(hj + xp.uint32(t), xp) % xp.uint32(VOCAB - 1) + 1) for t in range(EDGE_LEN)], -1
        ).astype(xp.int32)
        prob = ((hj >> 8) % xp.uint32(self.grid) + 1).astype(xp.float32) / self.grid
        done = (hj >> 20) % xp.uint32(max(self.done_every, 1)) == 0
        if not self.invalid_every:
            return edges, prob, done & (self.done_every > 0)
        valid = (hj >> 26) % xp.uint32(self.invalid_every) != 0
        return edges, prob, done & (self.done_every > 0), valid

    def predict(self, xp, salt, path, edge):
        h = _hash(xp, salt[1], _last_node(xp, path), edge)
        node = xp.stack(
            [(_mix(h + xp.uint32(t), xp) % xp.uint32(VOCAB - 1) + 1) for t in range(NODE_LEN)], -1
        ).astype(xp.int32)
        failure = (h >> 24) % xp.uint32(max(self.fail_every, 1)) == 0
        return node, failure & (self.fail_every > 0)

    def value(self, xp, salt, path):
        h = _hash(xp, salt[2], path.nodes, path.edges, path.length[:, None])
        return ((h >> 4) % xp.uint32(self.grid)).astype(xp.float32) / self.grid

    def jax(self) -> SearchModels:
        return SearchModels(
            propose=lambda params, key, root, path: self.propose(jnp, params, path),
            predict=lambda params, root, path, edge: self.predict(jnp, params, path, edge),
            value=lambda params, root, path: self.value(jnp, params, path),
        )

    def numpy(self, salt):
        """Per-node callables for the reference (a batch of one, through the same code)."""
        salt = np.asarray(salt, np.uint32)
        one = lambda p: _NpPath(p["nodes"][None], p["edges"][None], np.array([p["length"]]))

        def propose(p):
            return tuple(x[0] for x in self.propose(np, salt, one(p)))

        def predict(p, edge):
            node, failure = self.predict(np, salt, one(p), np.asarray(edge)[None])
            return node[0], bool(failure[0])

        return propose, predict, lambda p: self.value(np, salt, one(p))[0]


@dataclasses.dataclass
class _NpPath:
    nodes: np.ndarray
    edges: np.ndarray
    length: np.ndarray


def hash_roots(rng, n=PROBLEMS) -> SearchRoot:
    return SearchRoot(
        node=jnp.asarray(rng.integers(1, VOCAB, (n, NODE_LEN)), jnp.int32),
        instruction=jnp.asarray(rng.integers(1, VOCAB, (n, 2)), jnp.int32),
        state=jnp.zeros((n, 1), jnp.float32),
    )


def salts(rng) -> jax.Array:
    return jnp.asarray(rng.integers(0, 2**32, 3, dtype=np.uint64).astype(np.uint32))


def with_params(models: SearchModels, params) -> SearchModels:
    return dataclasses.replace(models, params=params)


KEYS = jax.random.split(jax.random.key(0), PROBLEMS)

FULL = SearchConfig(
    iterations=5,
    frontier=2,
    width=2,
    node_len=NODE_LEN,
    edge_len=EDGE_LEN,
    proposals=3,
    max_depth=3,
)
STARVE = SearchConfig(  # width 1 < proposals 3: a leaf often loses all its proposals
    iterations=5,
    frontier=2,
    width=1,
    node_len=NODE_LEN,
    edge_len=EDGE_LEN,
    proposals=3,
    max_depth=3,
)
TREE = SearchConfig(
    iterations=4,
    frontier=2,
    width=2,
    node_len=NODE_LEN,
    edge_len=EDGE_LEN,
    max_depth=3,
    variant="tree",
)
DFS = SearchConfig(
    iterations=4,
    frontier=2,
    width=2,
    node_len=NODE_LEN,
    edge_len=EDGE_LEN,
    proposals=3,
    max_depth=3,
)
CHAIN = SearchConfig(
    iterations=4,
    frontier=1,
    width=1,
    node_len=NODE_LEN,
    edge_len=EDGE_LEN,
    proposals=3,
    variant="chain",
)
HASH = {
    # A coarse grid: many ties in Q and S. Some proposals invalid in "full" and "dfs".
    "full": (FULL, HashModels(3, grid=8, invalid_every=4), False),
    "starve": (STARVE, HashModels(3, grid=8, done_every=0, fail_every=0, invalid_every=4), False),
    "tree": (TREE, HashModels(2, grid=8), False),
    "dfs": (DFS, HashModels(3, invalid_every=4), True),
    "chain": (CHAIN, HashModels(3, done_every=0, fail_every=0), False),
}
_JAX_MODELS = {name: spec[1].jax() for name, spec in HASH.items()}


Q_ULPS = 0 if jax.default_backend() == "cpu" else 1


def run_hash(name, roots, params):
    cfg, _, dfs = HASH[name]
    return run(
        with_params(_JAX_MODELS[name], params), roots, KEYS[: roots.node.shape[0]], cfg, dfs=dfs
    )


def problem(x, i):
    return jax.tree.map(lambda a: np.asarray(a[i]), x)


# ----------------------------------------------------------------------------- reference


def assert_matches_reference(name, roots, params):
    cfg, hash_models, dfs = HASH[name]
    plans, trees = run_hash(name, roots, params)
    for i in range(roots.node.shape[0]):
        plan, tree = problem(plans, i), problem(trees, i)
        nodes, plan_ids = reference_search(
            *hash_models.numpy(params),
            np.asarray(roots.node[i]),
            iterations=cfg.iterations,
            frontier=cfg.frontier,
            width=cfg.width,
            proposals=cfg.num_proposals,
            alpha=cfg.alpha,
            max_depth=cfg.depth,
            edge_len=cfg.edge_len,
            variant=cfg.variant,
            order="dfs" if dfs else "q",
        )
        n = len(nodes)
        assert int(tree.cursor) == n
        np.testing.assert_array_equal(tree.valid, np.arange(cfg.capacity) < n)
        expect = {
            "parent": [x.parent for x in nodes],
            "depth": [x.depth for x in nodes],
            "rank": [x.rank for x in nodes],
            "node_tokens": [x.node for x in nodes],
            "edge_tokens": [x.edge for x in nodes],
            "prior": [x.prior for x in nodes],
            "score": [x.score for x in nodes],
            "value": [x.value for x in nodes],
            "visits": [x.visits for x in nodes],
            "value_sum": [x.value_sum for x in nodes],
            "expanded": [x.expanded for x in nodes],
            "terminal": [x.terminal for x in nodes],
            "failure": [x.failure for x in nodes],
        }
        for field, want in expect.items():
            got = getattr(tree, field)[:n]
            np.testing.assert_array_equal(
                got, np.asarray(want, got.dtype), err_msg=f"{name} {field}"
            )
        # W and N are exact; Q = W / N is one division, correctly rounded on a CPU and
        # within an ulp of it on a GPU (measured on an H200: 1 ulp at most)
        np.testing.assert_array_max_ulp(
            np.asarray(q_values(tree))[:n], np.asarray([x.q for x in nodes], np.float32), Q_ULPS
        )
        np.testing.assert_array_equal(plan.node_ids[: len(plan_ids)], plan_ids)
        assert int(plan.length) == len(plan_ids) - 1


@pytest.mark.parametrize("name", ["full", "starve", "tree", "dfs", "chain"])
def test_search_matches_plain_python_reference(name):
    rng = np.random.default_rng(1)
    roots, params = hash_roots(rng), salts(rng)
    assert_matches_reference(name, roots, params)


def test_reference_comparison_exercises_branching_terminals_and_failures():
    """Guards the test above against vacuous trees: the full config really branches."""
    rng = np.random.default_rng(1)
    _, trees = run_hash("full", hash_roots(rng), salts(rng))
    t = jax.tree.map(np.asarray, trees)
    # Most problems grow past one round (dead ends and `<done>` may end a tree early).
    assert (t.cursor > 1 + FULL.frontier * FULL.width).mean() >= 0.5
    assert (t.cursor > 2 * FULL.frontier * FULL.width).any()
    assert t.failure.any() and (t.terminal & ~t.failure).any()
    assert (t.depth == FULL.depth).any()
    _, trees = run_hash("starve", hash_roots(rng), salts(rng))
    t = jax.tree.map(np.asarray, trees)
    childless = [
        t.expanded[i] & ~np.isin(np.arange(STARVE.capacity), t.parent[i]) for i in range(PROBLEMS)
    ]
    assert np.any(childless)  # leaves expanded with every proposal out-scored or invalid


def assert_same_search(plain, given, seed: int, cfg, dfs: bool):
    """The plans and trees of two models on the same hashed problems are identical.
    Returns the problems (roots, params, keys)."""
    rng = np.random.default_rng(seed)
    roots, params = hash_roots(rng), salts(rng)
    keys = KEYS[:PROBLEMS]
    want = run(with_params(plain, params), roots, keys, cfg, dfs=dfs)
    got = run(with_params(given, params), roots, keys, cfg, dfs=dfs)
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(a, b)
    return roots, params, keys


def test_values_that_predict_gives_replace_the_value_calls_for_children():
    """A predict that also returns V of the extended paths, with a value call that is
    wrong past the root: the same trees as the plain models, so V came from predict."""
    cfg, hashed, dfs = HASH["full"]
    plain = _JAX_MODELS["full"]

    def predict(params, root, path, edge):
        node, failure = plain.predict(params, root, path, edge)
        child = extend_paths(path, edge, node, jnp.zeros_like(path.length))
        return node, failure, hashed.value(jnp, params, child)

    def value(params, root, path):
        return jnp.where(path.length == 0, plain.value(params, root, path), jnp.nan)

    given = SearchModels(propose=plain.propose, predict=predict, value=value)
    roots, params, keys = assert_same_search(plain, given, 3, cfg, dfs)
    with pytest.raises(ValueError, match="predict returned 4 outputs"):
        bad = lambda params, root, path, edge: (*predict(params, root, path, edge), None)
        run(with_params(dataclasses.replace(given, predict=bad), params), roots, keys, cfg)


def test_the_context_propose_gives_comes_back_to_predict_with_each_childs_leaf():
    """A propose that hands over its leaves' last nodes, and a predict that takes the node
    it extends from that context alone (its path's nodes blanked to it): the plain
    models' trees, so every child got its own leaf's context."""
    cfg, hashed, dfs = HASH["full"]
    plain = _JAX_MODELS["full"]

    def propose(params, key, root, path):
        out = plain.propose(params, key, root, path)
        valid = out[3] if len(out) == 4 else jnp.ones_like(out[2])
        return (*out[:3], valid, _last_node(jnp, path))

    def predict(params, root, path, edge, last, leaf):
        blank = dataclasses.replace(
            path, nodes=jnp.broadcast_to(last[leaf][:, None], path.nodes.shape)
        )
        return plain.predict(params, root, blank, edge)

    given = dataclasses.replace(plain, propose=propose, predict=predict)
    roots, params, keys = assert_same_search(plain, given, 4, cfg, dfs)
    with pytest.raises(ValueError, match="propose returned 6 outputs"):
        bad = lambda *a: (*propose(*a), None)
        run(with_params(dataclasses.replace(given, propose=bad), params), roots, keys, cfg)


def test_unrolled_rounds_bound_their_paths_and_grow_the_fori_loop_trees():
    """SearchConfig.unroll: the fori loop's trees, and every model call of a round gets a
    bound on its paths (`Path.max_length`: the round, at most the depth limit; one more
    for the children) that holds, with `<pad>` in every slot past it. The models break
    (NaN probabilities, failures, NaN values) where a bound does not hold, so a wrong
    bound would change the trees."""
    cfg, _, dfs = HASH["full"]
    plain = _JAX_MODELS["full"]
    bounds = {"propose": [], "predict": [], "value": []}

    def holds(call, path):
        bounds[call].append(path.max_length)  # at trace time: one entry a call site
        within = path.length <= path.max_length
        blank = jnp.all(path.nodes[:, path.max_length + 1 :] == 0, (1, 2))
        return within & blank & jnp.all(path.edges[:, path.max_length :] == 0, (1, 2))

    def propose(params, key, root, path):
        edges, prob, done, valid = plain.propose(params, key, root, path)
        return edges, jnp.where(holds("propose", path)[:, None], prob, jnp.nan), done, valid

    def predict(params, root, path, edge):
        node, failure = plain.predict(params, root, path, edge)
        return node, failure | ~holds("predict", path)

    def value(params, root, path):
        return jnp.where(holds("value", path), plain.value(params, root, path), jnp.nan)

    rng = np.random.default_rng(5)
    roots, params = hash_roots(rng), salts(rng)
    want = run(with_params(plain, params), roots, KEYS[:PROBLEMS], cfg)
    given = SearchModels(propose, predict, value, params)
    got = run(given, roots, KEYS[:PROBLEMS], dataclasses.replace(cfg, unroll=True))
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(a, b)
    assert cfg.iterations == 5 and cfg.depth == 3
    assert bounds == {
        "propose": [0, 1, 2, 2, 2],
        "predict": [0, 1, 2, 2, 2],
        "value": [0, 1, 2, 3, 3, 3],
    }


# ----------------------------------------------------------------------------- invariants


def check_invariants(plan, tree, cfg):
    n = int(tree.cursor)
    valid = np.arange(cfg.capacity) < n
    np.testing.assert_array_equal(tree.valid, valid)
    parent, depth = tree.parent[:n], tree.depth[:n]
    # Parent pointers form a tree rooted at 0, created parents-first.
    assert parent[0] == -1 and (parent[1:] >= 0).all() and (parent[1:] < np.arange(1, n)).all()
    np.testing.assert_array_equal(depth[1:], depth[parent[1:]] + 1)
    assert depth.max() <= cfg.depth
    # Only expanded, non-terminal nodes have children (an expanded leaf may have none).
    parents = np.unique(parent[1:])
    assert tree.expanded[parents].all() and not tree.terminal[parents].any()
    assert not tree.expanded[n:].any() and not (tree.terminal & tree.expanded).any()
    # Backups: N(root) counts every evaluated node; W(i) sums the values of i's subtree.
    assert tree.visits[0] == n
    in_subtree = np.zeros((n, n), bool)  # [i, j]: j is in the subtree of i
    for j in range(n):
        i = j
        while i >= 0:
            in_subtree[i, j] = True
            i = parent[i]
    np.testing.assert_array_equal(tree.visits[:n], in_subtree.sum(1))
    np.testing.assert_allclose(tree.value_sum[:n], in_subtree @ tree.value[:n], rtol=1e-6)
    q = np.asarray(q_values(tree))
    assert ((q >= 0) & (q <= 1)).all()
    assert (tree.value[:n][tree.failure[:n]] == 0).all()
    # The plan is a root-to-leaf path of tree edges ending at the best candidate.
    length = int(plan.length)
    ids = plan.node_ids[: length + 1]
    assert ids[0] == 0 and (plan.node_ids[length + 1 :] == -1).all()
    np.testing.assert_array_equal(parent[ids[1:]], ids[:-1])
    np.testing.assert_array_equal(plan.nodes[: length + 1], tree.node_tokens[ids])
    np.testing.assert_array_equal(plan.edges[:length], tree.edge_tokens[ids[1:]])
    assert not plan.edges[length:].any() and not plan.nodes[length + 1 :].any()
    candidates = valid & ~tree.expanded & ~tree.failure
    complete = candidates & tree.terminal
    end = ids[-1]
    assert bool(plan.complete) == complete.any()
    if complete.any():
        candidates = complete
    if candidates.any():
        assert candidates[end] and q[end] == q[candidates].max()
    else:
        assert end == 0
    assert float(plan.value) == q[end]


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_tree_invariants_hold_on_random_models(seed):
    rng = np.random.default_rng(seed)
    plans, trees = run_hash("full", hash_roots(rng), salts(rng))
    for i in range(PROBLEMS):
        check_invariants(problem(plans, i), problem(trees, i), FULL)


@settings(max_examples=10, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_problems_of_a_batch_are_independent(seed):
    rng = np.random.default_rng(seed)
    params, roots, others = salts(rng), hash_roots(rng), hash_roots(rng)
    mixed = jax.tree.map(lambda a, b: a.at[1:].set(b[1:]), roots, others)
    first = problem(run_hash("full", roots, params), 0)
    second = problem(run_hash("full", mixed, params), 0)
    jax.tree.map(np.testing.assert_array_equal, first, second)


# ----------------------------------------------------------------------------- table models
#
# An explicit tree per problem in root.state (float32 tables indexed by node id):
# children[n, j] (ids; 0 = none), prob[n, j], value[n], done[n] (the edge into n is
# terminal), failure[n]. Nodes are [id, depth] tokens, edges [child id].


def _table_propose(params, key, root, path):
    t, n = root.state, _last_node(jnp, path)[:, 0]
    children = t["children"][n]
    return children[..., None], t["prob"][n], t["done"][children]


def _table_predict(params, root, path, edge):
    child = edge[:, 0]
    depth = path.length + 1
    return jnp.stack([child, depth], -1), root.state["failure"][child]


def _table_value(params, root, path):
    return root.state["value"][_last_node(jnp, path)[:, 0]]


TABLE_MODELS = SearchModels(_table_propose, _table_predict, _table_value)


def table_roots(tables: dict) -> SearchRoot:
    n = tables["value"].shape[0]
    return SearchRoot(
        node=jnp.zeros((n, 2), jnp.int32),
        instruction=jnp.zeros((n, 1), jnp.int32),
        state=jax.tree.map(jnp.asarray, tables),
    )


def full_tree_tables(rng, problems: int, k: int, depth: int, noise: float):
    """Complete k-ary trees with edge success probabilities; V is the success probability
    of the best completion through a node, exact at leaves and noisy elsewhere."""
    sizes = [k**d for d in range(depth + 1)]
    n = sum(sizes)
    ids = np.arange(n)
    kids = ids[:, None] * k + np.arange(1, k + 1)
    children = np.where(kids < n, kids, 0)
    node_depth = np.repeat(np.arange(depth + 1), sizes)
    p_edge = rng.uniform(0.5, 1.0, (problems, n))
    p_edge[:, 0] = 1.0
    reach = np.ones((problems, n))  # success probability of the path root..n
    for i in range(1, n):
        reach[:, i] = reach[:, (i - 1) // k] * p_edge[:, i]
    best = reach.copy()  # success probability of the best completion through n
    for i in range(n - 1 - sizes[-1], -1, -1):
        best[:, i] = best[:, i * k + 1 : i * k + 1 + k].max(1)
    value = best * np.exp(noise * rng.standard_normal((problems, n)))
    value = np.where(node_depth == depth, reach, np.clip(value, 0.0, 1.0))
    leaves = ids[node_depth == depth]
    tables = {
        "children": np.broadcast_to(children, (problems, n, k)).astype(np.int32),
        "prob": rng.uniform(0.05, 1.0, (problems, n, k)).astype(np.float32),  # an uninformed LM
        "value": value.astype(np.float32),
        "done": np.broadcast_to(node_depth == depth, (problems, n)).copy(),
        "failure": np.zeros((problems, n), bool),
    }
    return tables, leaves[np.argmax(reach[:, leaves], 1)]


BEST_PATH = SearchConfig(iterations=6, frontier=2, width=3, node_len=2, edge_len=1, max_depth=4)


@pytest.fixture(scope="module")
def best_path_problems():
    """1,000 random depth-4, 3-ary trees with known path success probabilities."""
    tables, best = full_tree_tables(np.random.default_rng(0), 1000, k=3, depth=4, noise=0.05)
    return table_roots(tables), best, jax.random.split(jax.random.key(1), 1000)


def plan_ends(plans) -> np.ndarray:
    """The table id (first token) of every plan's last node."""
    nodes, length = np.asarray(plans.nodes), np.asarray(plans.length)
    return nodes[np.arange(nodes.shape[0]), length, 0]


def test_search_finds_the_best_path_in_95_percent_of_seeds(best_path_problems):
    roots, best, keys = best_path_problems
    plans, _ = run(TABLE_MODELS, roots, keys, BEST_PATH)
    found = (plan_ends(plans) == best) & np.asarray(plans.complete)
    assert found.mean() >= 0.95, found.mean()


def test_tree_variant_scores_by_lm_confidence_not_value(best_path_problems):
    """With an LM that knows nothing about success, the Tree variant rarely finds the best
    path, and its tree is what the priors alone dictate: a node is worth the prior of its
    incoming edge, whatever the value model says."""
    roots, best, keys = best_path_problems
    cfg = dataclasses.replace(BEST_PATH, variant="tree")
    plans, trees = run(TABLE_MODELS, roots, keys, cfg)
    assert (plan_ends(plans) == best).mean() < 0.2
    values = roots.state["value"]
    scrambled = dataclasses.replace(roots, state={**roots.state, "value": values[:, ::-1]})
    jax.tree.map(
        np.testing.assert_array_equal, (plans, trees), run(TABLE_MODELS, scrambled, keys, cfg)
    )
    t = jax.tree.map(np.asarray, trees)
    np.testing.assert_array_equal(t.value, np.where(t.valid, t.prior, 0))


# ----------------------------------------------------------------------------- variants


def _path_dict(plan, d: int) -> dict:
    """The prefix of a plan ending at depth d, laid out as the reference's path."""
    nodes = np.where(np.arange(plan.nodes.shape[0])[:, None] <= d, plan.nodes, 0)
    edges = np.where(np.arange(plan.edges.shape[0])[:, None] < d, plan.edges, 0)
    return {"nodes": nodes, "edges": edges, "length": d}


@pytest.mark.parametrize("alpha", [0.5, 1.0])
def test_chain_variant_is_one_greedy_path(alpha):
    """Greedy whatever alpha: at alpha = 1, S = Q(leaf) ties every sibling."""
    rng = np.random.default_rng(2)
    params = salts(rng)
    cfg = dataclasses.replace(CHAIN, alpha=alpha)
    models = with_params(_JAX_MODELS["chain"], params)
    plans, trees = run(models, hash_roots(rng), KEYS, cfg)
    propose = HASH["chain"][1].numpy(params)[0]
    for i in range(PROBLEMS):
        plan, tree = problem(plans, i), problem(trees, i)
        n = 1 + CHAIN.iterations  # this model has no terminals, so the chain never stops
        assert int(tree.cursor) == n
        np.testing.assert_array_equal(tree.parent[:n], np.arange(-1, n - 1))
        np.testing.assert_array_equal(plan.node_ids, np.arange(n))
        for d in range(n - 1):
            edges, prob, _ = propose(_path_dict(plan, d))
            assert tree.rank[d + 1] == np.argmax(prob)
            np.testing.assert_array_equal(plan.edges[d], edges[np.argmax(prob)])


DFS_ALL = (
    SearchConfig(  # one leaf per round: 7 rounds expand the 7 inner nodes of a 2-ary depth-3 tree
        iterations=7,
        frontier=1,
        width=2,
        node_len=NODE_LEN,
        edge_len=EDGE_LEN,
        proposals=3,
        max_depth=3,
    )
)


def test_dfs_enumerates_every_path_in_preorder_whatever_the_values():
    rng = np.random.default_rng(3)
    roots, params = hash_roots(rng), salts(rng)
    chain_models = _JAX_MODELS["chain"]  # no terminals: every branch runs to the depth limit
    plans, trees = run(with_params(chain_models, params), roots, KEYS, DFS_ALL, dfs=True)
    other_values = params.at[2].add(np.uint32(12345))
    _, other = run(with_params(chain_models, other_values), roots, KEYS, DFS_ALL, dfs=True)
    every = {r for d in range(1, 4) for r in np.ndindex(*(2,) * d)}  # rank tuples of 2-ary depth 3
    for i in range(PROBLEMS):
        plan, tree, tree2 = problem(plans, i), problem(trees, i), problem(other, i)
        n = int(tree.cursor)
        np.testing.assert_array_equal(tree.parent, tree2.parent)
        np.testing.assert_array_equal(tree.rank, tree2.rank)
        assert not np.array_equal(tree.value, tree2.value)
        ranks = []
        for j in range(1, n):
            r, k = [], j
            while k > 0:
                r.append(int(tree.rank[k]))
                k = tree.parent[k]
            ranks.append(tuple(reversed(r)))
        assert n == 1 + len(every) and set(ranks) == every
        expanded_in_order = list(dict.fromkeys(tree.parent[1:n]))
        preorder = sorted(expanded_in_order, key=lambda k: ranks[k - 1] if k else ())
        assert expanded_in_order == preorder
        leaves = np.flatnonzero(tree.depth[:n] == 3)
        assert plan.node_ids[3] == leaves[np.argmax(tree.value[leaves])]


def test_dfs_default_depth_fits_its_float32_preorder_keys():
    """M = 16, K = J = 2: depth M would need 3^16 > 2^24 keys; the default is 15."""
    cfg = SearchConfig(iterations=16, frontier=1, width=2, node_len=NODE_LEN, edge_len=EDGE_LEN)
    assert (
        dfs_config(cfg).depth == 15
        and dfs_config(dataclasses.replace(cfg, iterations=4)).depth == 4
    )
    root = problem(hash_roots(np.random.default_rng(0), 1), 0)
    models = with_params(_JAX_MODELS["tree"], salts(np.random.default_rng(0)))
    _, tree = jax.eval_shape(lambda r: dfs_search(models, r, jax.random.key(0), cfg), root)
    assert tree.ancestors.shape == (cfg.capacity, 16)
    with pytest.raises(ValueError, match="max_depth=16 need .*max_depth <= 15"):
        dfs_config(dataclasses.replace(cfg, max_depth=16))


def test_dfs_preorder_keys_take_no_matmul():
    """A GPU's default matmul precision (TF32) rounds float32 products: keys of 3^15 would
    lose their last digits. Sums of exact products do not."""
    cfg = SearchConfig(iterations=16, frontier=1, width=2, node_len=NODE_LEN, edge_len=EDGE_LEN)
    root = problem(hash_roots(np.random.default_rng(0), 1), 0)
    models = with_params(_JAX_MODELS["tree"], salts(np.random.default_rng(0)))
    _, tree = jax.eval_shape(lambda r: dfs_search(models, r, jax.random.key(0), cfg), root)
    tree = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), tree)
    jaxpr = jax.make_jaxpr(lambda t: _preorder_keys(t, base=3))(tree)
    assert "dot_general" not in str(jaxpr)


def bandit_tables(rng, problems: int, k: int, depth: int, noise: float):
    """Plug-shaped bandits: complete k-ary trees of `<done>`-at-depth plans, uniform
    proposals, V = the best completion's success probability + N(0, noise^2) everywhere.
    Returns (tables, success[problems, n]: the true success of a plan ending at node n,
    0 for an unfinished one)."""
    tables, _ = full_tree_tables(rng, problems, k, depth, noise=0.0)
    sizes = [k**d for d in range(depth + 1)]
    n = sum(sizes)
    node_depth = np.repeat(np.arange(depth + 1), sizes)
    best = tables["value"].astype(np.float64)  # exact (noise 0): best completion
    noisy = best + noise * rng.standard_normal(best.shape)
    tables["value"] = np.clip(noisy, 0.0, 1.0).astype(np.float32)
    tables["prob"] = np.full((problems, n, k), 1.0 / k, np.float32)
    return tables, np.where(node_depth == depth, best, 0.0)


def test_complete_plans_first_beats_the_highest_value_leaf_on_noisy_bandits():
    """Each unexpanded leaf has Q = V, so the highest-Q leaf is often a shallow leaf whose
    noise flatters it; preferring `<done>` leaves finishes more tasks."""
    cfg = SearchConfig(iterations=4, frontier=1, width=3, node_len=2, edge_len=1, max_depth=3)
    tables, success = bandit_tables(np.random.default_rng(5), 400, k=3, depth=3, noise=0.1)
    keys = jax.random.split(jax.random.key(2), 400)
    plans, trees = run(TABLE_MODELS, table_roots(tables), keys, cfg)
    t = jax.tree.map(np.asarray, trees)
    q = np.where(t.valid & ~t.expanded & ~t.failure, t.value_sum / np.maximum(t.visits, 1), -1)
    highest_q = t.node_tokens[np.arange(400), q.argmax(1), 0]
    rows = np.arange(400)
    first, other = success[rows, plan_ends(plans)].mean(), success[rows, highest_q].mean()
    assert first > other + 0.05, (first, other)
    assert np.asarray(plans.complete).mean() > 0.9


# An explicit two-level tree for "keep the best": A (id 1) has high Q but unconfident
# edges, B (id 2) low Q and confident edges.
KEEP_TABLES = {
    "children": np.array([[1, 2], [3, 4], [5, 6], [0, 0], [0, 0], [0, 0], [0, 0]], np.int32),
    "prob": np.array([[0.5, 0.5], [0.1, 0.1], [0.9, 0.8], *[[0, 0]] * 4], np.float32),
    "value": np.array([0.5, 0.9, 0.2, 0.5, 0.5, 0.5, 0.5], np.float32),
    "done": np.zeros(7, bool),
    "failure": np.zeros(7, bool),
}


@pytest.mark.parametrize("alpha, kept", [(1.0, [3, 4]), (0.0, [5, 6])])
def test_keep_the_best_moves_budget_to_high_q_or_confident_edges(alpha, kept):
    cfg = SearchConfig(
        iterations=2, frontier=2, width=1, node_len=2, edge_len=1, proposals=2, alpha=alpha
    )
    roots = table_roots(jax.tree.map(lambda a: a[None], KEEP_TABLES))
    _, trees = run(TABLE_MODELS, roots, KEYS[:1], cfg)
    tree = problem(trees, 0)
    np.testing.assert_array_equal(tree.node_tokens[1:5, 0], [1, 2, *kept])
    loser = 2 if alpha == 1.0 else 1  # the leaf whose proposals were all out-scored
    assert tree.expanded[loser] and loser not in tree.parent  # expanded, no children


def test_starved_leaf_leaves_the_frontier_and_ends_no_plan():
    """At alpha = 0, A (Q 0.9) loses both its children to B's confident edges in round 2.
    It is expanded all the same: round 3 does not reselect it, and the plan (Q 0.9 > 0.5)
    does not stop at it."""
    cfg = SearchConfig(
        iterations=3, frontier=2, width=1, node_len=2, edge_len=1, proposals=2, alpha=0.0
    )
    roots = table_roots(jax.tree.map(lambda a: a[None], KEEP_TABLES))
    plans, trees = run(TABLE_MODELS, roots, KEYS[:1], cfg)
    plan, tree = problem(plans, 0), problem(trees, 0)
    n = int(tree.cursor)
    assert tree.expanded[1] and 1 not in tree.parent[:n]
    np.testing.assert_array_equal(tree.parent[3:n], [2, 2, 3, 3])  # round 3: 5 and 6, not A
    assert plan.node_ids[1] == 2


# A root with two children whose edges the tests below make NaN, invalid or `<done>`.
PAIR_TABLES = {
    "children": np.array([[1, 2], [3, 4], [5, 6], *[[0, 0]] * 4], np.int32),
    "prob": np.array([[0.5, 0.5], [0.5, 0.25], [0.5, 0.25], *[[0.5, 0.5]] * 4], np.float32),
    "value": np.array([0.5, 0.9, 0.6, 0.5, 0.5, 0.5, 0.5], np.float32),
    "done": np.zeros(7, bool),
    "failure": np.zeros(7, bool),
}
PAIR = SearchConfig(iterations=2, frontier=1, width=2, node_len=2, edge_len=1, proposals=2)


def pair_roots(**changes) -> SearchRoot:
    tables = {k: np.array(v) for k, v in PAIR_TABLES.items()}
    for name, (index, x) in changes.items():
        tables[name][index] = x
    return table_roots(jax.tree.map(lambda a: a[None], tables))


def check_allocation(tree):
    """Valid nodes are the prefix [0, cursor), each a child of an earlier node, and the
    root counts every one of them."""
    n = int(tree.cursor)
    np.testing.assert_array_equal(tree.valid, np.arange(tree.valid.shape[0]) < n)
    assert (tree.parent[1:n] >= 0).all() and (tree.parent[1:n] < np.arange(1, n)).all()
    assert tree.visits[0] == n


@pytest.mark.parametrize("alpha", [0.0, 0.5])
def test_nan_probability_takes_no_slot(alpha):
    """lax.top_k sorts NaN first: a NaN score must not take (or leave a hole in) a slot."""
    cfg = dataclasses.replace(PAIR, alpha=alpha)
    plans, trees = run(TABLE_MODELS, pair_roots(prob=((0, 0), np.nan)), KEYS[:1], cfg)
    tree = problem(trees, 0)
    check_allocation(tree)
    assert int(tree.cursor) == 4  # root, 2, and 2's two children
    np.testing.assert_array_equal(tree.node_tokens[1:4, 0], [2, 5, 6])
    assert np.isfinite(tree.score).all() and np.isfinite(tree.prior).all()


def test_nan_probability_takes_no_slot_where_proposals_outnumber_the_budget():
    """J = 2 proposals for B K = 1 slot: the NaN must not win it from the 0.5 one (S is the
    probability at alpha 0)."""
    cfg = dataclasses.replace(PAIR, alpha=0.0, width=1, iterations=1)
    plans, trees = run(TABLE_MODELS, pair_roots(prob=((0, 0), np.nan)), KEYS[:1], cfg)
    tree = problem(trees, 0)
    check_allocation(tree)
    assert int(tree.cursor) == 2 and int(tree.node_tokens[1, 0]) == 2


def test_values_are_clipped_to_0_1_and_nan_counts_as_no_success():
    cfg = dataclasses.replace(PAIR, iterations=1)
    roots = pair_roots(value=((slice(1, 3),), [np.nan, 7.0]))
    plans, trees = run(TABLE_MODELS, roots, KEYS[:1], cfg)
    plan, tree = problem(plans, 0), problem(trees, 0)
    check_allocation(tree)
    np.testing.assert_array_equal(tree.value[:3], [0.5, 0.0, 1.0])
    np.testing.assert_array_equal(np.asarray(q_values(tree))[:3], [0.5, 0.0, 1.0])
    assert plan.node_ids[1] == 2 and float(plan.value) == 1.0


def _masked_propose(params, key, root, path):
    """Table proposals with valid = prob > 0.2 (the mask, not the number, decides)."""
    edges, prob, done = _table_propose(params, key, root, path)
    return edges, prob, done, prob > 0.2


MASKED_MODELS = dataclasses.replace(TABLE_MODELS, propose=_masked_propose)
MASKED = SearchConfig(iterations=3, frontier=2, width=1, node_len=2, edge_len=1, proposals=2)


def test_invalid_proposals_take_no_slot_or_budget():
    """Round 2: A (node 1) has no valid proposal: its share of the B * K = 2 budget goes to
    B (node 2), which keeps both its proposals, and A's invalid edges take no slot."""
    roots = pair_roots(prob=((1,), [0.1, 0.1]))
    _, trees = run(MASKED_MODELS, roots, KEYS[:1], MASKED)
    tree = problem(trees, 0)
    check_allocation(tree)
    np.testing.assert_array_equal(tree.parent[1:5], [0, 0, 2, 2])
    np.testing.assert_array_equal(tree.node_tokens[1:5, 0], [1, 2, 5, 6])
    assert 1 not in tree.parent and tree.expanded[1]


def test_leaf_without_valid_proposal_leaves_the_frontier():
    """A (Q 0.9) is a dead end: after its round it is never selected again, and the
    plan does not end at it."""
    roots = pair_roots(prob=((1,), [0.1, 0.1]))
    plans, trees = run(MASKED_MODELS, roots, KEYS[:1], MASKED)
    plan, tree = problem(plans, 0), problem(trees, 0)
    n = int(tree.cursor)
    assert 1 not in tree.parent[:n] and int(plan.node_ids[1]) == 2
    assert tree.expanded[3:5].all()  # round 3 took B's two children, not A again


@pytest.mark.parametrize(
    "valid, match",
    [
        (lambda p: p[:, :1] > 0, r"propose returned valid of shape \(1, 1\); expected \(1, 2\)"),
        (lambda p: p, "propose returned valid of dtype float32; expected bool"),
    ],
)
def test_propose_valid_mask_of_the_wrong_shape_or_dtype_is_a_value_error(valid, match):
    def propose(params, key, root, path):
        edges, prob, done = _table_propose(params, key, root, path)
        return edges, prob, done, valid(prob)

    models = dataclasses.replace(TABLE_MODELS, propose=propose)
    root = problem(pair_roots(), 0)
    with pytest.raises(ValueError, match=match):
        jax.eval_shape(lambda r: search(models, r, jax.random.key(0), PAIR), root)


@pytest.mark.parametrize("done", [False, True])
def test_plan_prefers_a_complete_plan_over_a_higher_value_leaf(done):
    """Node 1 (V 0.9) is unfinished; node 2 (V 0.6) is `<done>` when `done`."""
    cfg = dataclasses.replace(PAIR, iterations=1)
    plans, _ = run(TABLE_MODELS, pair_roots(done=((2,), done)), KEYS[:1], cfg)
    plan = problem(plans, 0)
    assert int(plan.node_ids[1]) == (2 if done else 1) and bool(plan.complete) == done


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"width": 0}, "width=0"),
        ({"alpha": 1.5}, "alpha=1.5"),
        ({"variant": "beam"}, "unknown search variant 'beam'"),
        ({"variant": "chain"}, "frontier=1, width=2"),
        ({"proposals": 1}, "proposals=1"),
    ],
)
def test_bad_config_is_a_value_error(changes, match):
    base = dict(iterations=2, frontier=1, width=2, node_len=2, edge_len=1)
    with pytest.raises(ValueError, match=match):
        SearchConfig(**{**base, **changes})


def test_model_output_of_the_wrong_shape_is_a_value_error():
    def propose(params, key, root, path):
        edges, prob, done = _table_propose(params, key, root, path)
        return edges, prob[:, :1], done

    models = dataclasses.replace(TABLE_MODELS, propose=propose)
    root = problem(table_roots(jax.tree.map(lambda a: a[None], KEEP_TABLES)), 0)
    cfg = SearchConfig(iterations=1, frontier=1, width=2, node_len=2, edge_len=1)
    with pytest.raises(
        ValueError, match=r"propose returned prob of shape \(1, 1\); expected \(1, 2\)"
    ):
        jax.eval_shape(lambda r: search(models, r, jax.random.key(0), cfg), root)
    bad_root = dataclasses.replace(root, node=np.zeros(3, np.int32))
    with pytest.raises(ValueError, match=r"root.node has shape \(3,\)"):
        jax.eval_shape(lambda r: search(TABLE_MODELS, r, jax.random.key(0), cfg), bad_root)


# ----------------------------------------------------------------------------- recording


def test_search_tree_recording_is_written_atomically(tmp_path):
    from vinejax.viz.search_tree import save_search_tree

    rng = np.random.default_rng(1)
    plans, trees = run_hash("full", hash_roots(rng), salts(rng))
    out = save_search_tree(tmp_path / "tree.rrd", problem(trees, 0), problem(plans, 0))
    assert out.read_bytes()[:4] == b"RRF2" and out.stat().st_size > 1000
    assert [p.name for p in tmp_path.iterdir()] == ["tree.rrd"]
    with pytest.raises(ValueError, match="takes one tree"):
        save_search_tree(tmp_path / "batch.rrd", trees, plans)
