"""Records and plug-in points of the System 2 search: config, root, path context, models, plan.

Shapes use C = capacity, D = depth limit, L = node_len, E = edge_len, B = frontier
(leaves expanded per round), J = proposals per leaf, K = children kept per leaf.
A problem batch adds a leading axis to every array (`jax.vmap` over problems).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax

from vinejax.types import pytree_dataclass, static_field

VARIANTS = ("full", "tree", "chain")


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """Static sizes and knobs of one search (hashable: pass as a static jit argument).

    iterations: M, rounds of select / expand / evaluate / back up.
    frontier: B, frontier leaves expanded per round (Top-B by Q).
    width: K, children kept per expanded leaf on average: a round keeps at most B * K
      children, so the tree holds at most 1 + M * B * K nodes.
    node_len / edge_len: token lengths of a node string (scene graph) and an edge string.
    proposals: edges proposed per leaf (the beam width); None means `width`. With
      proposals > width, S decides which B * K of the B * proposals candidates are kept.
    alpha: weight of Q(parent) against P(edge | parent) in S.
    max_depth: D, no node deeper than D is created; None means `iterations` (for
      `dfs_search`, at most the largest D its preorder keys can represent).
    variant: "full" (V from the value model), "tree" (V replaced by the LM confidence
      P(edge | parent) of the edge into a node), "chain" (frontier 1, width 1: one
      greedy edge per round, no branching).
    unroll: unroll the M rounds (fewer device round trips at small batch, longer compile);
      each round then tells the models how deep its paths can be (`Path.max_length`).
    """

    iterations: int
    frontier: int
    width: int
    node_len: int
    edge_len: int
    proposals: int | None = None
    alpha: float = 0.5
    max_depth: int | None = None
    variant: str = "full"
    unroll: bool = False

    def __post_init__(self):
        for name in ("iterations", "frontier", "width", "node_len", "edge_len"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"SearchConfig.{name}={value!r}; expected an int >= 1")
        for name, floor in (("proposals", self.width), ("max_depth", 1)):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < floor):
                raise ValueError(
                    f"SearchConfig.{name}={value!r}; expected None or an int >= {floor}"
                )
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"SearchConfig.alpha={self.alpha!r}; expected a number in [0, 1]")
        if self.variant not in VARIANTS:
            raise ValueError(
                f"unknown search variant {self.variant!r}; known: {', '.join(VARIANTS)}"
            )
        if self.variant == "chain" and (self.width, self.frontier) != (1, 1):
            # A round may give one leaf up to frontier * width children (see search.py).
            raise ValueError(
                "the chain variant grows one edge per round (frontier=1, width=1); "
                f"got frontier={self.frontier}, width={self.width}"
            )

    @property
    def num_proposals(self) -> int:
        return self.width if self.proposals is None else self.proposals

    @property
    def depth(self) -> int:
        return self.iterations if self.max_depth is None else self.max_depth

    @property
    def capacity(self) -> int:
        return 1 + self.iterations * self.frontier * self.width

    @property
    def children_per_round(self) -> int:
        return self.frontier * self.width


@pytree_dataclass
class SearchRoot:
    """One planning problem. The search reads only `node`; the rest is context for the models.

    node: int[L], n_0 (the scene graph of s0 as tokens).
    instruction: int[I], the instruction l as tokens.
    state: s0 as the models want it (state tokens, features, any pytree).
    """

    node: jax.Array
    instruction: jax.Array
    state: Any


@pytree_dataclass
class Path:
    """Root-to-node histories z, laid out in fixed slots for a leading batch [n].

    nodes: int[n, D + 1, L], n_0 .. n_D; rows past `length` are zeros.
    edges: int[n, D, E], e_0 .. e_{D-1} (e_d leads from n_d to n_{d+1}); rows from
      `length` on are zeros.
    length: int[n], edges on the path (the depth of its last node).
    node_ids: int[n, D + 1], tree indices of n_0 .. n_length, -1 after.
    max_length: a bound on `length` known when the search is traced (the rounds of an
      unrolled search know how deep the tree can be), or None (D). A model may read only
      the slots up to it: every slot after is `<pad>`.
    """

    nodes: jax.Array
    edges: jax.Array
    length: jax.Array
    node_ids: jax.Array
    max_length: int | None = static_field(default=None)


@pytree_dataclass
class Plan:
    """The chosen root-to-node path of one search.

    nodes: int[D + 1, L], edges: int[D, E] (zeros past `length`), length: int[] (edges),
    node_ids: int[D + 1] (-1 past length), value: float[] (Q of the last node),
    complete: bool[] (the last edge is `<done>` and the last node is not a failure; the
      plan is incomplete only when the tree holds no complete candidate).
    """

    nodes: jax.Array
    edges: jax.Array
    length: jax.Array
    node_ids: jax.Array
    value: jax.Array
    complete: jax.Array


# The three model calls. Each sees one problem (its `root`) and a batch of paths;
# `jax.vmap` over problems turns each into one call for the whole problem batch.
#
# propose(params, key, root, path[B])
#     -> (edges int[B, J, E], prob float[B, J], done bool[B, J][, valid bool[B, J][, context]])
#   J edge slots for the last node of each path, with P(edge | path) in [0, 1], whether
#   the edge is terminal (`<done>`) and, optionally, whether the slot holds a proposal
#   at all (constrained decoding may find fewer than J valid edges). The 3-tuple means
#   every slot is valid. context: anything propose computed about the B paths that
#   predict can reuse (a model's KV cache of them, say); the search hands it back.
# predict(params, root, path[N], edge int[N, E][, context, leaf int[N]])
#     -> (node int[N, L], failure bool[N][, value float[N]])
#   the next node after `edge` from the last node of each path (greedy world model),
#   whether that node is predicted to be in the failure set F and, optionally, the value
#   of the path extended by them, as `value` would give it (a model that reads the same
#   history to predict the node can give it for less than another call). Where propose
#   gave a context, predict also gets it and, per child, the propose row (leaf) whose
#   path it extends: path[i] is propose's path[leaf[i]].
# value(params, root, path[N]) -> float[N] in [0, 1]
#   V(last node | z, l, s0): the success probability of each path's last node.
ProposeFn = Callable[[Any, jax.Array, SearchRoot, Path], tuple[Any, ...]]
PredictFn = Callable[..., tuple[jax.Array, ...]]  # (params, root, path, edge[, context, leaf])
ValueFn = Callable[[Any, SearchRoot, Path], jax.Array]


@pytree_dataclass
class SearchModels:
    """The System 2 model functions and their parameters (a pytree: params are traced,
    the functions are static, so a jitted search takes models as an ordinary argument).

    Out-of-contract numbers are repaired, not raised (a jitted search cannot raise on
    values, and one bad row must not corrupt a whole batch of trees):
    - a proposal whose prob is not finite (NaN, +-inf) is invalid, like valid=False:
      it takes no slot and no budget; a finite prob is clipped to [0, 1];
    - V is clipped to [0, 1] and a non-finite V counts 0, "no success": a learned value
      that breaks down on a node should not steer the search towards it.
    A leaf with no valid proposal leaves the frontier with no children (a dead end).
    """

    propose: ProposeFn = static_field()
    predict: PredictFn = static_field()
    value: ValueFn = static_field()
    params: Any = None
