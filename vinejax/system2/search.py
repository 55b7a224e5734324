"""Feasibility-guided tree search of System 2 (VINE, Algorithm 1) as one pure JAX function.

For one problem (`search_batch` vmaps over problems; jit the caller):

    evaluate the root: N(n_0) = 1, W(n_0) = V(n_0)
    repeat M times:
        leaves <- the Top-B frontier leaves by Q = W / N              (masked lax.top_k)
        mark the leaves expanded: they leave the frontier
        J edge proposals e per leaf with P(e | leaf)                    (one propose call, B paths)
        S(leaf, e) = alpha Q(leaf) + (1 - alpha) P(e | leaf)            (all B * J candidates)
        keep the best B * K valid candidates by S                       (lax.top_k)
        n' <- world model(path, e), greedy, for every kept candidate    (one predict call, B * K)
        V(n') <- value model(path to n'), or predict's own              (one value call, B * K)
        back up N += 1, W += V(n') on n' and its ancestors              (scatter-adds, in order)
    plan <- the root-to-node path of the highest-Q complete candidate (else any candidate)

    run = jax.jit(search_batch, static_argnames="cfg")
    plans, trees = run(models, roots, jax.random.split(key, num_problems), cfg)

The loop over rounds is a `lax.fori_loop` (unrolled, `SearchConfig.unroll`, a Python
loop whose rounds shape their model calls to the tree's depth so far); nothing loops
over nodes in Python. Every array has a static shape: the tree holds 1 + M * B * K
nodes (`tree.py`).

Decisions where the paper's description leaves room (the stored copy of arXiv
2512.03913 available while writing this held the abstract and introduction only, so the
loop above follows DESIGN.md's account of Algorithm 1):

- "Keep the best". The capacity 1 + M * B * K budgets K children per expanded leaf,
  and the models run once per round over those B * K children. S ranks all B * J
  (leaf, proposal) candidates of a round *across* leaves and the best B * K are kept.
  alpha Q(leaf) is the same for siblings, so S can only matter as a comparison between
  leaves: it moves expansion budget towards leaves of high Q (alpha -> 1) or towards
  confident edges wherever they are (alpha -> 0), and one leaf may receive up to
  min(J, B * K) children. With J = K (the default) every proposal is kept and S only
  orders the children: a round's children are allocated in descending S, so S breaks
  later ties in Q. A selected leaf is expanded whether or not any of its proposals
  is kept (the paper expands every selected leaf; reselecting a starved leaf each
  round would hold a frontier slot for nothing); proposals that were not kept are
  discarded, as in a beam.
- Invalid proposals: propose may mark slots invalid (`valid`), and a non-finite
  probability makes a slot invalid too. Invalid candidates score -inf before Top-B*K,
  so they take neither a tree slot nor budget; a leaf without a valid proposal is a
  dead end (expanded, no children). Kept children take consecutive slots by a
  cumulative sum of the keep mask, so no ordering of scores can leave a hole.
  Finite probabilities are clipped to [0, 1], V to [0, 1] with non-finite V read as 0
  (see `SearchModels`), so Q stays in [0, 1] and finite.
- Context: propose may return a fifth output, anything it learnt about the B paths
  (the trained model's KV cache of them); predict then gets it with each child's leaf,
  so the children's histories are not read twice.
- Frontier: valid nodes that are not expanded, not terminal and above the depth limit
  D. Terminal: the edge into the node is `<done>` (propose's `done`) or the world model
  predicts a failure. A predicted failure is worth 0 whatever the value model says (the
  TD target of a failed transition is 0) and never ends a plan.
- Backup: plain means (no discount), every evaluation counted once on every node of its
  path, the root's own evaluation included, so N(root) = number of evaluated nodes and
  Q(n) is the mean value of n's subtree.
- Plan: candidates are valid, unexpanded, non-failure nodes (frontier leaves, `<done>`
  leaves, leaves at the depth limit). Complete candidates (`<done>` leaves) come first:
  the plan is the highest-Q complete candidate when there is one, else the highest-Q
  candidate (then `Plan.complete` is False); the root alone if there is none. Every
  candidate is unexpanded, so its Q is its own V, and highest-Q alone would return a
  shallow leaf with an optimistic V over any plan that reaches `<done>`.
- Ties: lower index first, everywhere (`lax.top_k` and `argmax` guarantee it). Among
  leaves, the lower node id (earlier allocation); among candidates, leaf rank then
  proposal index.
- Variants (`SearchConfig.variant`): "full" evaluates with the value model; "tree"
  evaluates a node by the LM's confidence in the edge that produced it, P(e | parent)
  (the root counts 1), and never calls the value model. The per-edge probability, not
  the path product, so that Q has no bias towards shallow nodes and the plan (the
  highest-Q leaf) is not pulled towards short paths. "chain" is frontier 1 and width
  1, one edge per round: the most probable valid one of its J proposals whatever alpha
  (at alpha = 1, S would tie every sibling); `variants.search_config` gives it the base's
  J, since one beam is token-greedy and can miss the most probable edge.
- DFS (`dfs_search`): the ablation baseline. Same tree and models, but leaves are taken
  in depth-first preorder of their edge ranks and each keeps its first K valid
  proposals in proposal order, so the tree it builds does not depend on Q, S or V; V
  only picks the plan among the leaves it reached. Preorder keys are float32 base-(J+1)
  numbers, exact while (J + 1)^D <= 2^24: max_depth=None means the largest such
  D <= M rather than M.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import lax

from vinejax.system2.base import Path, Plan, SearchConfig, SearchModels, SearchRoot
from vinejax.system2.tree import (
    Tree,
    add_children,
    backup,
    child_slots,
    extend_paths,
    gather_paths,
    init_tree,
    plan_end,
    q_values,
    trace_plan,
)
from vinejax.types import replace

# Float32 represents integers exactly up to 2^24; DFS preorder keys must stay below.
_MAX_PREORDER_KEY = 2**24


def search(
    models: SearchModels, root: SearchRoot, key: jax.Array, cfg: SearchConfig
) -> tuple[Plan, Tree]:
    """Tree search for one problem.

    Args:
      models: propose / predict / value functions and their params (see `base.py`).
      root: the problem (n_0, instruction, s0).
      key: consumed; round m passes its own split to `propose`.
      cfg: static sizes and knobs.

    Returns:
      (plan, tree): the plan to the best node, and the whole tree (capacity 1 + M B K).
    """
    return _search(models, root, key, cfg, order="q")


def dfs_search(
    models: SearchModels, root: SearchRoot, key: jax.Array, cfg: SearchConfig
) -> tuple[Plan, Tree]:
    """Fixed-order (depth-first) exhaustive expansion to depth cfg.depth, the ablation baseline.

    B leaves per round in preorder, each keeping its first K valid proposals in proposal
    order. With M * B >= 1 + K + ... + K^(D-1) it enumerates every path of the K-ary
    tree of depth D. Same arguments and results as `search`; alpha and S play no part.
    max_depth=None means min(M, the deepest D with (J + 1)^D <= 2^24).
    """
    return _search(models, root, key, dfs_config(cfg), order="dfs")


def dfs_config(cfg: SearchConfig) -> SearchConfig:
    """cfg with the depth `dfs_search` uses: float32 preorder keys in base J + 1 are exact
    while (J + 1)^D <= 2^24, so max_depth=None becomes the largest such D <= M."""
    base = cfg.num_proposals + 1
    deepest = 1
    while base ** (deepest + 1) <= _MAX_PREORDER_KEY:
        deepest += 1
    if cfg.max_depth is None:
        return dataclasses.replace(cfg, max_depth=min(cfg.iterations, deepest))
    if cfg.max_depth > deepest:
        raise ValueError(
            f"dfs_search orders nodes by float32 preorder keys; proposals={cfg.num_proposals} "
            f"and max_depth={cfg.max_depth} need (proposals + 1)^max_depth <= 2^24: "
            f"max_depth <= {deepest}"
        )
    return cfg


def search_batch(
    models: SearchModels, roots: SearchRoot, keys: jax.Array, cfg: SearchConfig, *, dfs=False
) -> tuple[Plan, Tree]:
    """`search` (or `dfs_search`) vmapped over problems: roots and keys carry a leading [P]."""
    fn = dfs_search if dfs else search
    return jax.vmap(lambda r, k: fn(models, r, k, cfg))(roots, keys)


def sharded_search(models, roots, keys, cfg: SearchConfig, *, dfs: bool = False, mesh=None):
    """`search_batch` with its problems split over the "data" axis of `mesh`.

    Same arguments and results as `search_batch` (roots and keys carry a leading [P]);
    model params are replicated. mesh=None means `parallel.make_mesh()` over all
    devices; P must split over the data axis. Each device searches its P / n problems.
    """
    from vinejax import parallel

    mesh = parallel.make_mesh() if mesh is None else mesh
    roots, keys = parallel.shard_batch((roots, keys), mesh)
    program = _sharded_search_program(cfg, dfs, mesh)
    return program(parallel.replicate(models, mesh), roots, keys)


@functools.cache
def _sharded_search_program(cfg: SearchConfig, dfs: bool, mesh):
    from vinejax import parallel

    local = lambda models, roots, keys: search_batch(models, roots, keys, cfg, dfs=dfs)
    return parallel.sharded_jit(local, mesh, replicated=1, sharded=2)


# ----------------------------------------------------------------------------- the loop


def _search(models, root, key, cfg, order):
    _check_root(root, cfg)
    tree = init_tree(root.node, cfg.capacity, cfg.depth, cfg.edge_len)
    ids = jnp.zeros((1,), jnp.int32)
    value = _evaluate(models, root, gather_paths(tree, ids, 0), tree.prior[ids], cfg)
    tree = backup(replace(tree, value=tree.value.at[0].set(value[0])), ids, value)

    keys = jax.random.split(key, cfg.iterations)
    if cfg.unroll:
        # Round m's leaves are at depth <= m: each round's model calls read only the path
        # slots that can hold tokens (shorter prefills and caches in the early rounds).
        for m in range(cfg.iterations):
            tree = _round(models, root, keys[m], tree, cfg, order, min(m, cfg.depth - 1))
    else:
        body = lambda m, tree: _round(models, root, keys[m], tree, cfg, order)
        tree = lax.fori_loop(0, cfg.iterations, body, tree)

    return trace_plan(tree, plan_end(tree)), tree


def _round(models, root, key, tree: Tree, cfg: SearchConfig, order: str, max_length=None) -> Tree:
    """One round; max_length: a bound on the selected leaves' depth (`Path.max_length`)."""
    b, p, k = cfg.frontier, cfg.num_proposals, cfg.width  # B, J, K
    q = q_values(tree)

    # Select: Top-B frontier leaves (by Q, or by preorder for DFS). They leave the
    # frontier now, whether or not any of their proposals is kept.
    frontier = tree.valid & ~tree.expanded & ~tree.terminal & (tree.depth < cfg.depth)
    priority = q if order == "q" else -_preorder_keys(tree, base=p + 1)
    _, leaves = lax.top_k(jnp.where(frontier, priority, -jnp.inf), b)
    selected = frontier[leaves]  # [B], False where fewer than B leaves are open
    expanded = tree.expanded.at[jnp.where(selected, leaves, tree.capacity)].set(True, mode="drop")
    tree = replace(tree, expanded=expanded)
    path = gather_paths(tree, leaves, max_length)

    # Propose and score every valid (leaf, proposal) candidate; keep the best B * K.
    edges, prob, done, valid, context = _propose(models, key, root, path, cfg)
    valid = valid & selected[:, None]
    score = cfg.alpha * q[leaves][:, None] + (1.0 - cfg.alpha) * prob  # [B, J]
    if order == "dfs":
        in_order = -(jnp.arange(b)[:, None] * p + jnp.arange(p)).astype(jnp.float32)
        rank_key = jnp.where(jnp.cumsum(valid, axis=1) <= k, in_order, -jnp.inf)
    elif cfg.variant == "chain":
        rank_key = prob  # greedy decoding; at alpha = 1 S ties every sibling
    else:
        rank_key = score
    rank_key = jnp.where(valid, rank_key, -jnp.inf)  # finite wherever valid
    best, cand = lax.top_k(rank_key.reshape(-1), b * k)
    keep = best > -jnp.inf
    leaf, j = cand // p, cand % p

    # Predict the children and evaluate them: one call each over the B * K candidates.
    parent_path = jax.tree.map(lambda x: x[leaf], path)
    edge = edges[leaf, j]
    nodes, failure, value = _predict(models, root, parent_path, edge, cfg, context, leaf)
    ids = jnp.where(keep, child_slots(tree, keep), -1)
    if value is None or cfg.variant == "tree":
        child = extend_paths(parent_path, edge, nodes, ids)
        value = _evaluate(models, root, child, prob[leaf, j], cfg)
    value = jnp.where(failure, 0.0, value)

    return add_children(
        tree,
        keep=keep,
        parent=leaves[leaf],
        rank=j,
        edges=edge,
        nodes=nodes,
        prior=prob[leaf, j],
        score=score[leaf, j],
        value=value,
        terminal=done[leaf, j] | failure,
        failure=failure,
    )


def _preorder_keys(tree: Tree, base: int) -> jax.Array:
    """float32[C]: position of each node in depth-first preorder of edge ranks.

    Node keys are the ranks (+1) along the path as base-`base` digits, most significant
    first: an ancestor sorts before its descendants, which sort before its next sibling.
    """
    rows = tree.ancestors[:, 1:]  # [C, D]
    digits = jnp.where(rows >= 0, tree.rank[jnp.maximum(rows, 0)] + 1, 0).astype(jnp.float32)
    weights = float(base) ** jnp.arange(tree.max_depth - 1, -1, -1, dtype=jnp.float32)
    # products and sums of integers below 2^24: exact in float32, where a matmul would
    # round them on GPUs (TF32 by default) and break the preorder at depths dfs allows
    return jnp.sum(digits * weights, -1)


# ----------------------------------------------------------------------------- model calls


def _propose(models: SearchModels, key, root, path: Path, cfg: SearchConfig):
    """(edges, prob, done, valid, context or None) with prob clipped to [0, 1] and 0 where
    invalid; a non-finite prob marks its slot invalid."""
    out = models.propose(models.params, key, root, path)
    if not isinstance(out, (tuple, list)) or len(out) not in (3, 4, 5):
        got = f"{len(out)} outputs" if isinstance(out, (tuple, list)) else type(out).__name__
        raise ValueError(
            f"propose returned {got}; expected (edges, prob, done[, valid[, context]])"
        )
    b, p = path.length.shape[0], cfg.num_proposals
    edges, prob, done = out[:3]
    _check_shape("propose", "edges", edges, (b, p, cfg.edge_len), integer=True)
    _check_shape("propose", "prob", prob, (b, p))
    _check_shape("propose", "done", done, (b, p))
    valid = jnp.ones((b, p), bool)
    if len(out) >= 4:
        _check_shape("propose", "valid", out[3], (b, p), boolean=True)
        valid = out[3]
    prob = prob.astype(jnp.float32)
    valid = valid & jnp.isfinite(prob)
    prob = jnp.where(valid, jnp.clip(prob, 0.0, 1.0), 0.0)
    context = out[4] if len(out) == 5 else None
    return edges.astype(jnp.int32), prob, done.astype(bool), valid, context


def _predict(models: SearchModels, root, path: Path, edge, cfg: SearchConfig, context, leaf):
    """(nodes, failure, the children's values or None where predict gives none); propose's
    context, if any, goes back with the leaf (propose row) of each child."""
    extra = () if context is None else (context, leaf)
    out = models.predict(models.params, root, path, edge, *extra)
    if not isinstance(out, (tuple, list)) or len(out) not in (2, 3):
        got = f"{len(out)} outputs" if isinstance(out, (tuple, list)) else type(out).__name__
        raise ValueError(f"predict returned {got}; expected (node, failure[, value])")
    nodes, failure = out[:2]
    n = edge.shape[0]
    _check_shape("predict", "node", nodes, (n, cfg.node_len), integer=True)
    _check_shape("predict", "failure", failure, (n,))
    value = None
    if len(out) == 3:
        _check_shape("predict", "value", out[2], (n,))
        value = _in_contract(out[2])
    return nodes.astype(jnp.int32), failure.astype(bool), value


def _in_contract(value):
    """Out of contract: clip to [0, 1]; NaN / inf means "no success" (see SearchModels)."""
    value = value.astype(jnp.float32)
    return jnp.where(jnp.isfinite(value), jnp.clip(value, 0.0, 1.0), 0.0)


def _evaluate(models: SearchModels, root, path: Path, prior, cfg: SearchConfig):
    """Per-node evaluation: V from the value model, or P(incoming edge) ("tree" variant)."""
    if cfg.variant == "tree":
        return prior
    value = models.value(models.params, root, path)
    _check_shape("value", "value", value, prior.shape)
    return _in_contract(value)


def _check_shape(fn: str, name: str, x, shape: tuple, integer: bool = False, boolean=False):
    if getattr(x, "shape", None) != tuple(shape):
        raise ValueError(
            f"{fn} returned {name} of shape {getattr(x, 'shape', type(x))}; expected {tuple(shape)}"
        )
    if integer and not jnp.issubdtype(x.dtype, jnp.integer):
        raise ValueError(f"{fn} returned {name} of dtype {x.dtype}; expected integer tokens")
    if boolean and x.dtype != jnp.bool_:
        raise ValueError(f"{fn} returned {name} of dtype {x.dtype}; expected bool")


def _check_root(root: SearchRoot, cfg: SearchConfig):
    shape = getattr(root.node, "shape", None)
    if shape != (cfg.node_len,):
        raise ValueError(
            f"root.node has shape {shape}; expected (node_len,) = ({cfg.node_len},) "
            "(vmap over problems for a batch)"
        )
