"""The search tree as a struct of fixed-size arrays, and the operations the search needs.

Node 0 is the root; nodes are allocated compactly in creation order, so [0, cursor)
are the valid nodes. Each node stores its ancestor row (ancestors[i, d] is the id of
i's ancestor at depth d, i itself at d = depth[i], -1 deeper), which turns a backup
into scatter-adds over the rows of the new nodes and a path into one gather.

Shapes: C = capacity, D = depth limit, L = node_len, E = edge_len.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vinejax.system2.base import Path, Plan
from vinejax.types import pytree_dataclass
from vinejax.types import replace as _replace


@pytree_dataclass
class Tree:
    parent: jax.Array  # int32[C], -1 for the root and for free slots
    depth: jax.Array  # int32[C], edges from the root
    ancestors: jax.Array  # int32[C, D + 1]
    rank: jax.Array  # int32[C], index of the incoming edge among the parent's proposals
    node_tokens: jax.Array  # int32[C, L]
    edge_tokens: jax.Array  # int32[C, E], the incoming edge (zeros for the root)
    prior: jax.Array  # float32[C], P(incoming edge | parent); 1 for the root
    score: jax.Array  # float32[C], S = alpha Q(parent) + (1 - alpha) P(edge | parent)
    value: jax.Array  # float32[C], the evaluation backed up from this node (0 for failures)
    visits: jax.Array  # int32[C], N
    value_sum: jax.Array  # float32[C], W
    valid: jax.Array  # bool[C], allocated
    expanded: jax.Array  # bool[C], selected for expansion (off the frontier; children optional)
    terminal: jax.Array  # bool[C], ends its branch: a `<done>` edge or a predicted failure
    failure: jax.Array  # bool[C], predicted to be in the failure set F
    cursor: jax.Array  # int32[], number of allocated nodes (the next free slot)

    @property
    def capacity(self) -> int:
        return self.parent.shape[-1]

    @property
    def max_depth(self) -> int:
        return self.ancestors.shape[-1] - 1


def init_tree(root_node: jax.Array, capacity: int, max_depth: int, edge_len: int) -> Tree:
    """A tree holding only the root (not yet evaluated: N = W = 0)."""
    root_node = jnp.asarray(root_node, jnp.int32)
    c, d = capacity, max_depth
    ancestors = jnp.full((c, d + 1), -1, jnp.int32).at[0, 0].set(0)
    first = jnp.arange(c) == 0
    return Tree(
        parent=jnp.full((c,), -1, jnp.int32),
        depth=jnp.zeros((c,), jnp.int32),
        ancestors=ancestors,
        rank=jnp.zeros((c,), jnp.int32),
        node_tokens=jnp.zeros((c, root_node.shape[-1]), jnp.int32).at[0].set(root_node),
        edge_tokens=jnp.zeros((c, edge_len), jnp.int32),
        prior=first.astype(jnp.float32),
        score=jnp.zeros((c,), jnp.float32),
        value=jnp.zeros((c,), jnp.float32),
        visits=jnp.zeros((c,), jnp.int32),
        value_sum=jnp.zeros((c,), jnp.float32),
        valid=first,
        expanded=jnp.zeros((c,), bool),
        terminal=jnp.zeros((c,), bool),
        failure=jnp.zeros((c,), bool),
        cursor=jnp.ones((), jnp.int32),
    )


def q_values(tree: Tree) -> jax.Array:
    """Q = W / N per node: float32[C], 0 where N = 0."""
    return tree.value_sum / jnp.maximum(tree.visits, 1).astype(tree.value_sum.dtype)


def backup(tree: Tree, ids: jax.Array, values: jax.Array) -> Tree:
    """Adds values[j] to W and 1 to N of node ids[j] and all its ancestors.

    ids: int[n] (out-of-range ids are skipped), values: float[n]. N is one scatter-add
    over the ancestor rows. W takes the nodes one after another, each a scatter-add over
    its own ancestors (distinct rows): the float sums then run in one fixed order on
    every device, where one scatter-add of them all is a GPU's atomics, whose order
    changes from run to run (and with it the last bit of Q, and a near tie's plan). On a
    CPU the order, and so every bit, is the same as one scatter-add's.
    """
    rows = tree.ancestors.at[ids].get(mode="fill", fill_value=-1)  # [n, D + 1]
    rows = jnp.where(rows >= 0, rows, tree.capacity)
    values = values.astype(jnp.float32)
    value_sum = tree.value_sum
    for j in range(ids.shape[0]):  # n = B K: a few small scatters a round
        value_sum = value_sum.at[rows[j]].add(values[j], mode="drop")
    return _replace(
        tree, value_sum=value_sum, visits=tree.visits.at[rows.reshape(-1)].add(1, mode="drop")
    )


def gather_paths(tree: Tree, ids: jax.Array, max_length: int | None = None) -> Path:
    """The root-to-node paths of nodes ids: int[n] (one gather of the ancestor rows), none
    longer than max_length (`Path.max_length`, when the caller knows one)."""
    rows = tree.ancestors[ids]  # [n, D + 1]
    nodes = jnp.where((rows >= 0)[..., None], tree.node_tokens[jnp.maximum(rows, 0)], 0)
    into = rows[:, 1:]  # the edge into the node at depth d + 1 is e_d
    edges = jnp.where((into >= 0)[..., None], tree.edge_tokens[jnp.maximum(into, 0)], 0)
    return Path(nodes, edges, tree.depth[ids], rows, max_length)


def extend_paths(path: Path, edges: jax.Array, nodes: jax.Array, ids: jax.Array) -> Path:
    """Each path with one more edge and node appended. edges: [n, E], nodes: [n, L], ids: [n]."""
    d = path.length[:, None]
    node_slot = jnp.arange(path.nodes.shape[1])[None, :] == d + 1  # [n, D + 1]
    edge_slot = jnp.arange(path.edges.shape[1])[None, :] == d  # [n, D]
    bound = path.max_length
    return Path(
        nodes=jnp.where(node_slot[..., None], nodes[:, None, :], path.nodes),
        edges=jnp.where(edge_slot[..., None], edges[:, None, :], path.edges),
        length=path.length + 1,
        node_ids=jnp.where(node_slot, ids[:, None], path.node_ids),
        max_length=None if bound is None else min(bound + 1, path.edges.shape[1]),
    )


def child_slots(tree: Tree, keep: jax.Array) -> jax.Array:
    """int32[n]: the slot of each kept child, cursor + (its rank among the kept), in order;
    capacity (out of range) where keep is False. keep: bool[n], any mask."""
    slot = tree.cursor + jnp.cumsum(keep, dtype=jnp.int32) - 1
    return jnp.where(keep, slot, tree.capacity)


def add_children(
    tree: Tree,
    keep: jax.Array,
    parent: jax.Array,
    rank: jax.Array,
    edges: jax.Array,
    nodes: jax.Array,
    prior: jax.Array,
    score: jax.Array,
    value: jax.Array,
    terminal: jax.Array,
    failure: jax.Array,
) -> Tree:
    """Allocates the kept children at [cursor, cursor + sum(keep)) and backs up their values.

    keep: bool[n], any mask: kept children take consecutive slots in their order in the
    batch (`child_slots`), so the valid nodes stay the prefix [0, cursor). Every other
    argument is per child: parent/rank int[n], edges int[n, E], nodes int[n, L],
    prior/score/value float[n], terminal/failure bool[n]. Marking parents expanded is
    the caller's business (a selected leaf is expanded whether or not it keeps a child).
    """
    ids = child_slots(tree, keep)
    depth = tree.depth[parent] + 1
    rows = tree.ancestors[parent]
    rows = jnp.where(jnp.arange(rows.shape[1])[None, :] == depth[:, None], ids[:, None], rows)

    def put(field, new):
        return field.at[ids].set(new.astype(field.dtype), mode="drop")

    tree = _replace(
        tree,
        parent=put(tree.parent, parent),
        depth=put(tree.depth, depth),
        ancestors=put(tree.ancestors, rows),
        rank=put(tree.rank, rank),
        node_tokens=put(tree.node_tokens, nodes),
        edge_tokens=put(tree.edge_tokens, edges),
        prior=put(tree.prior, prior),
        score=put(tree.score, score),
        value=put(tree.value, value),
        valid=put(tree.valid, keep),
        terminal=put(tree.terminal, terminal),
        failure=put(tree.failure, failure),
        cursor=tree.cursor + jnp.sum(keep, dtype=jnp.int32),
    )
    return backup(tree, ids, value)


def plan_candidates(tree: Tree) -> jax.Array:
    """bool[C]: nodes a plan may end at (frontier leaves and `<done>` leaves, not failures)."""
    return tree.valid & ~tree.expanded & ~tree.failure


def complete(tree: Tree) -> jax.Array:
    """bool[C]: nodes that end a complete plan (a `<done>` edge into a non-failure)."""
    return tree.valid & tree.terminal & ~tree.failure


def plan_end(tree: Tree) -> jax.Array:
    """int[]: the node the plan ends at: the highest-Q complete candidate if there is one,
    else the highest-Q candidate, else the root.

    Every candidate is an unexpanded leaf (N = 1, Q = V), so Q alone would rank a
    shallow, unfinished leaf with an optimistic V above every `<done>` leaf; a plan that
    stops short of `<done>` does not finish the task however good its V.
    """
    candidates = plan_candidates(tree)
    done = candidates & complete(tree)
    candidates = jnp.where(done.any(), done, candidates)
    return jnp.argmax(jnp.where(candidates, q_values(tree), -jnp.inf))


def trace_plan(tree: Tree, end: jax.Array) -> Plan:
    """The plan from the root to node `end` (int[]): one gather of its ancestor row."""
    path = gather_paths(tree, end[None])
    take = lambda x: x[0]
    return Plan(
        nodes=take(path.nodes),
        edges=take(path.edges),
        length=take(path.length),
        node_ids=take(path.node_ids),
        value=q_values(tree)[end],
        complete=complete(tree)[end],
    )
