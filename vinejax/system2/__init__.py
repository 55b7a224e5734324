"""System 2: the high-level planner (proposals, world model, learned value) and its tree search."""

from vinejax.system2.base import Path, Plan, SearchConfig, SearchModels, SearchRoot
from vinejax.system2.search import dfs_search, search, search_batch, sharded_search
from vinejax.system2.tree import Tree, q_values

__all__ = [
    "Path",
    "Plan",
    "SearchConfig",
    "SearchModels",
    "SearchRoot",
    "Tree",
    "dfs_search",
    "q_values",
    "search",
    "search_batch",
    "sharded_search",
]
