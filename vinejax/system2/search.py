"""Feasibility-guided tree search of System 2 (VINE, Algorithm 1) as one pure JAX function.

For one problem (`search_batch` vmaps over problems; jit the caller):

    evaluate the root: N(n_0) = 1, W(n_0) = V(n_0)
    repeat M times:
        leaves <- the Top-B frontier leaves by Q = W / N              (masked lax.top_k)
        J edge proposals e per leaf with P(e | leaf)                    (one propose call, B paths)
        S(leaf, e) = alpha Q(leaf) + (1 - alpha) P(e | leaf)            (all B * J candidates)
        keep the best B * K candidates by S                             (lax.top_k)
        n' <- world model(path, e), greedy, for every kept candidate    (one predict call, B * K)
        V(n') <- value model(path to n')                                (one value call, B * K)
        back up N += 1, W += V(n') on n' and its ancestors              (one scatter-add)
    plan <- the root-to-node path of the plan candidate of highest Q

    run = jax.jit(search_batch, static_argnames="cfg")
    plans, trees = run(models, roots, jax.random.split(key, num_problems), cfg)

The loop over rounds is a `lax.fori_loop`; nothing loops over nodes in Python. Every
array has a static shape: the tree holds 1 + M * B * K nodes (`tree.py`).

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
  later ties in Q. A selected leaf none of whose proposals is kept stays on the
  frontier; proposals of an expanded leaf that were not kept are discarded, as in a
  beam.
- Frontier: valid nodes that are not expanded, not terminal and above the depth limit
  D. Terminal: the edge into the node is `<done>` (propose's `done`) or the world model
  predicts a failure. A predicted failure is worth 0 whatever the value model says (the
  TD target of a failed transition is 0) and never ends a plan.
- Backup: plain means (no discount), every evaluation counted once on every node of its
  path, the root's own evaluation included, so N(root) = number of evaluated nodes and
  Q(n) is the mean value of n's subtree.
- Plan: the highest-Q node among valid, unexpanded, non-failure nodes (frontier leaves,
  `<done>` leaves, leaves at the depth limit); the root alone if every child failed.
- Ties: lower index first, everywhere (`lax.top_k` and `argmax` guarantee it). Among
  leaves, the lower node id (earlier allocation); among candidates, leaf rank then
  proposal index.
- Variants (`SearchConfig.variant`): "full" evaluates with the value model; "tree"
  evaluates a node by the LM's confidence in the edge that produced it, P(e | parent)
  (the root counts 1), and never calls the value model. The per-edge probability, not
  the path product, so that Q has no bias towards shallow nodes and the plan (the
  highest-Q leaf) is not pulled towards short paths. "chain" is frontier 1 and width
  1, one edge per round (with J > 1 proposals, the most probable one: greedy decoding).
- DFS (`dfs_search`): the ablation baseline. Same tree and models, but leaves are taken
  in depth-first preorder of their edge ranks and each keeps its first K proposals in
  proposal order, so the tree it builds does not depend on Q, S or V; V only picks the
  plan among the leaves it reached.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from vinejax.system2.base import Path, Plan, SearchConfig, SearchModels, SearchRoot
from vinejax.system2.tree import (
    Tree,
    add_children,
    backup,
    extend_paths,
    gather_paths,
    init_tree,
    plan_candidates,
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

    B leaves per round in preorder, each keeping its first K proposals in proposal order.
    With M * B >= 1 + K + ... + K^(D-1) it enumerates every path of the K-ary tree of
    depth D. Same arguments and results as `search`; alpha and S play no part.
    """
    if (cfg.width + 1) ** cfg.depth > _MAX_PREORDER_KEY:
        raise ValueError(
            f"dfs_search orders nodes by float32 preorder keys; width={cfg.width} and "
            f"depth={cfg.depth} need (width + 1)^depth <= 2^24"
        )
    return _search(models, root, key, cfg, order="dfs")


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
    value = _evaluate(models, root, gather_paths(tree, ids), tree.prior[ids], cfg)
    tree = backup(replace(tree, value=tree.value.at[0].set(value[0])), ids, value)

    keys = jax.random.split(key, cfg.iterations)
    body = lambda m, tree: _round(models, root, keys[m], tree, cfg, order)
    tree = lax.fori_loop(0, cfg.iterations, body, tree, unroll=cfg.iterations if cfg.unroll else 1)

    end = jnp.argmax(jnp.where(plan_candidates(tree), q_values(tree), -jnp.inf))
    return trace_plan(tree, end), tree


def _round(models, root, key, tree: Tree, cfg: SearchConfig, order: str) -> Tree:
    b, p, k = cfg.frontier, cfg.num_proposals, cfg.width  # B, J, K
    q = q_values(tree)

    # Select: Top-B frontier leaves (by Q, or by preorder for DFS).
    frontier = tree.valid & ~tree.expanded & ~tree.terminal & (tree.depth < cfg.depth)
    priority = q if order == "q" else -_preorder_keys(tree, base=k + 1)
    top, leaves = lax.top_k(jnp.where(frontier, priority, -jnp.inf), b)
    path = gather_paths(tree, leaves)

    # Propose and score every (leaf, proposal) candidate; keep the best B * K.
    edges, prob, done = _propose(models, key, root, path, cfg)
    score = cfg.alpha * q[leaves][:, None] + (1.0 - cfg.alpha) * prob  # [B, J]
    if order == "q":
        rank_key = score
    else:
        j = jnp.arange(p)
        in_order = -(jnp.arange(b)[:, None] * p + j).astype(jnp.float32)
        rank_key = jnp.where(j < k, in_order, -jnp.inf)
    rank_key = jnp.where((top > -jnp.inf)[:, None], rank_key, -jnp.inf)
    best, cand = lax.top_k(rank_key.reshape(-1), b * k)
    keep = best > -jnp.inf  # a prefix: top_k sorts -inf last
    leaf, j = cand // p, cand % p

    # Predict the children and evaluate them: one call each over the B * K candidates.
    parent_path = jax.tree.map(lambda x: x[leaf], path)
    edge = edges[leaf, j]
    nodes, failure = _predict(models, root, parent_path, edge, cfg)
    ids = tree.cursor + jnp.arange(b * k, dtype=jnp.int32)
    value = _evaluate(models, root, extend_paths(parent_path, edge, nodes, ids), prob[leaf, j], cfg)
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
    return digits @ weights


# ----------------------------------------------------------------------------- model calls


def _propose(models: SearchModels, key, root, path: Path, cfg: SearchConfig):
    edges, prob, done = models.propose(models.params, key, root, path)
    b, p = path.length.shape[0], cfg.num_proposals
    _check_shape("propose", "edges", edges, (b, p, cfg.edge_len), integer=True)
    _check_shape("propose", "prob", prob, (b, p))
    _check_shape("propose", "done", done, (b, p))
    return edges.astype(jnp.int32), prob.astype(jnp.float32), done.astype(bool)


def _predict(models: SearchModels, root, path: Path, edge, cfg: SearchConfig):
    nodes, failure = models.predict(models.params, root, path, edge)
    n = edge.shape[0]
    _check_shape("predict", "node", nodes, (n, cfg.node_len), integer=True)
    _check_shape("predict", "failure", failure, (n,))
    return nodes.astype(jnp.int32), failure.astype(bool)


def _evaluate(models: SearchModels, root, path: Path, prior, cfg: SearchConfig):
    """Per-node evaluation: V from the value model, or P(incoming edge) ("tree" variant)."""
    if cfg.variant == "tree":
        return prior
    value = models.value(models.params, root, path)
    _check_shape("value", "value", value, prior.shape)
    return value.astype(jnp.float32)


def _check_shape(fn: str, name: str, x, shape: tuple, integer: bool = False):
    if getattr(x, "shape", None) != tuple(shape):
        raise ValueError(
            f"{fn} returned {name} of shape {getattr(x, 'shape', type(x))}; expected {tuple(shape)}"
        )
    if integer and not jnp.issubdtype(x.dtype, jnp.integer):
        raise ValueError(f"{fn} returned {name} of dtype {x.dtype}; expected integer tokens")


def _check_root(root: SearchRoot, cfg: SearchConfig):
    shape = getattr(root.node, "shape", None)
    if shape != (cfg.node_len,):
        raise ValueError(
            f"root.node has shape {shape}; expected (node_len,) = ({cfg.node_len},) "
            "(vmap over problems for a batch)"
        )
