"""Plain-Python reference of the System 2 tree search: one node at a time, lists and dicts.

It implements the algorithm as `vinejax.system2.search` documents it (selection, the
score S, keeping the best candidates, terminal and failure rules, backups, the plan and
every tie rule) without sharing any of its code, so the tests can compare whole trees.
Arithmetic is float32 like the JAX version; the tests use models whose values are
dyadic rationals, so sums are exact in any order.

Models are per-node callables on numpy arrays:
    propose(path) -> (edges int[P, E], prob float32[P], done bool[P][, valid bool[P]])
    predict(path, edge int[E]) -> (node int[L], failure bool)
    value(path) -> float32
where path = {"nodes": int[D + 1, L], "edges": int[D, E], "length": int}.
"""

from __future__ import annotations

import dataclasses

import numpy as np

f32 = np.float32


@dataclasses.dataclass
class Node:
    parent: int
    depth: int
    rank: int
    node: np.ndarray
    edge: np.ndarray
    prior: np.float32
    score: np.float32
    value: np.float32 = f32(0)
    visits: int = 0
    value_sum: np.float32 = f32(0)
    expanded: bool = False  # selected in some round, with or without children
    terminal: bool = False
    failure: bool = False

    @property
    def q(self) -> np.float32:
        return f32(self.value_sum) / f32(max(self.visits, 1))


def path_to(nodes: list[Node], i: int, max_depth: int) -> dict:
    chain = []
    while i >= 0:
        chain.append(i)
        i = nodes[i].parent
    chain.reverse()
    node_len, edge_len = nodes[0].node.shape[0], nodes[0].edge.shape[0]
    path_nodes = np.zeros((max_depth + 1, node_len), np.int32)
    path_edges = np.zeros((max_depth, edge_len), np.int32)
    for d, j in enumerate(chain):
        path_nodes[d] = nodes[j].node
        if d > 0:
            path_edges[d - 1] = nodes[j].edge
    return {"nodes": path_nodes, "edges": path_edges, "length": len(chain) - 1, "ids": chain}


def ranks_from_root(nodes: list[Node], i: int) -> tuple:
    ranks = []
    while nodes[i].parent >= 0:
        ranks.append(nodes[i].rank)
        i = nodes[i].parent
    return tuple(reversed(ranks))


def reference_search(
    propose,
    predict,
    value,
    root_node: np.ndarray,
    *,
    iterations: int,
    frontier: int,
    width: int,
    proposals: int,
    alpha: float,
    max_depth: int,
    edge_len: int,
    variant: str = "full",
    order: str = "q",
):
    """Returns (nodes: list[Node] in allocation order, plan: list of node ids root..end)."""

    def evaluate(i: int) -> np.float32:
        if nodes[i].failure:
            return f32(0)
        if variant == "tree":
            return nodes[i].prior
        v = f32(value(path_to(nodes, i, max_depth)))
        return f32(min(max(v, 0), 1)) if np.isfinite(v) else f32(0)

    def back_up(i: int, v: np.float32):
        while i >= 0:
            nodes[i].visits += 1
            nodes[i].value_sum = f32(nodes[i].value_sum + v)
            i = nodes[i].parent

    root = Node(
        -1, 0, 0, np.asarray(root_node, np.int32), np.zeros(edge_len, np.int32), f32(1), f32(0)
    )
    nodes = [root]
    root.value = evaluate(0)
    back_up(0, root.value)

    for _ in range(iterations):
        open_leaves = [
            i
            for i, n in enumerate(nodes)
            if not n.expanded and not n.terminal and n.depth < max_depth
        ]
        if order == "q":
            open_leaves.sort(key=lambda i: (-nodes[i].q, i))
        else:
            open_leaves.sort(key=lambda i: ranks_from_root(nodes, i))
        leaves = open_leaves[:frontier]
        for leaf in leaves:
            nodes[leaf].expanded = True  # off the frontier, even if no child is kept

        candidates = []  # (sort key, leaf, proposal index, edge, prob, done, score)
        for leaf_rank, leaf in enumerate(leaves):
            edges, prob, done, *valid = propose(path_to(nodes, leaf, max_depth))
            valid = valid[0] if valid else np.ones(proposals, bool)
            taken = 0  # valid proposals of this leaf so far (DFS keeps the first `width`)
            for j in range(proposals):
                if not valid[j] or not np.isfinite(prob[j]):
                    continue
                p = f32(min(max(f32(prob[j]), 0), 1))
                s = f32(f32(alpha) * nodes[leaf].q + f32(1.0 - alpha) * p)
                index = leaf_rank * proposals + j
                taken += 1
                if order == "dfs":
                    if taken > width:
                        continue
                    key = (index,)
                elif variant == "chain":
                    key = (-p, index)
                else:
                    key = (-s, index)
                candidates.append((key, leaf, j, edges[j], p, bool(done[j]), s))
        candidates.sort(key=lambda c: c[0])

        for _, leaf, j, edge, prob, done, s in candidates[: frontier * width]:
            node, failure = predict(path_to(nodes, leaf, max_depth), edge)
            child = Node(
                parent=leaf,
                depth=nodes[leaf].depth + 1,
                rank=j,
                node=np.asarray(node, np.int32),
                edge=np.asarray(edge, np.int32),
                prior=prob,
                score=s,
                terminal=done or bool(failure),
                failure=bool(failure),
            )
            nodes.append(child)
            i = len(nodes) - 1
            child.value = evaluate(i)
            back_up(i, child.value)

    # Complete plans (a `<done>` leaf that is not a failure) first, then any leaf.
    ends = [i for i, n in enumerate(nodes) if not n.expanded and not n.failure]
    ends = [i for i in ends if nodes[i].terminal] or ends
    end = min(ends, key=lambda i: (-nodes[i].q, i)) if ends else 0
    return nodes, path_to(nodes, end, max_depth)["ids"]
