"""Planning with a trained System 2 model: which path a search's plan follows, its true
success (level-1 ground truth, `eval.truth`) and its regret against the configuration's
best path.

A plan follows a path of its configuration when its edges, read from the root node, are
that path's plan followed by `<done>`. A plan that follows none (incomplete, or an order
the task does not list) succeeds with probability 0: the scripted operators have no
other way to execute it, and an unfinished plan does not complete the task.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.data import datasets
from vinejax.envs import registry
from vinejax.scene import text
from vinejax.system2 import Plan, SearchRoot


def roots(ds: datasets.Dataset, episodes) -> SearchRoot:
    """SearchRoots [P] of episodes: n_0, the instruction and the raw s0 (the model adapters
    normalise it)."""
    ep = ds.episodes
    idx = np.asarray(episodes)
    s0 = ds.frames.obs[datasets.frame_start(ds.record)[idx]]
    return SearchRoot(
        node=jnp.asarray(ep.node_tokens[idx, 0], jnp.int32),
        instruction=jnp.asarray(ep.instruction[idx], jnp.int32),
        state=jnp.asarray(s0, jnp.float32),
    )


def plan_edges(task, plan: Plan, root_node) -> list[tuple[int, int, int]] | None:
    """(verb, object, target) edges of one plan (numpy leaves), read against the root
    node; None where an edge does not parse."""
    node = text.parse_node(np.asarray(root_node))
    out = []
    for i in range(int(plan.length)):
        try:
            out.append(
                tuple(int(x) for x in text.parse_edge(np.asarray(plan.edges[i]), task, node))
            )
        except ValueError:
            return None
    return out


def followed_path(paths: dict, edges) -> str | None:
    """The name of the path (of a truth-table configuration entry) whose plan plus
    `<done>` the edges are; None if none."""
    if edges is None or not edges or edges[-1][0] != text.DONE:
        return None
    body = [list(e) for e in edges[:-1]]
    for name, r in paths.items():
        if [list(e) for e in r["plan"]] == body:
            return name
    return None


def path_success(r: dict) -> float:
    return r["successes"] / r["n"]


def regret(paths: dict, followed: str | None) -> dict:
    """{"path", "success", "best_path", "best_success", "regret"} of one plan."""
    best = max(paths, key=lambda p: path_success(paths[p]))
    success = 0.0 if followed is None else path_success(paths[followed])
    top = path_success(paths[best])
    return {
        "path": followed,
        "success": success,
        "best_path": best,
        "best_success": top,
        "regret": top - success,
    }


def plan_rows(task, ds: datasets.Dataset, episodes, plans: Plan, truth: dict) -> list[dict]:
    """One row per problem (episode) of a batch of plans [P]: its configuration, the path
    the plan follows, its true success, the best path's and the regret, V of the plan."""
    task = registry.get(task)
    ep = ds.episodes
    plans = jax.tree.map(np.asarray, plans)
    out = []
    for i, e in enumerate(np.asarray(episodes)):
        config = task.config_names[int(ep.config_id[e])]
        plan = jax.tree.map(lambda a, i=i: a[i], plans)
        edges = plan_edges(task, plan, ep.node_tokens[e, 0])
        followed = followed_path(truth[config], edges)
        out.append(
            {
                "episode": int(e),
                "config": config,
                "complete": bool(plan.complete),
                "value": float(plan.value),
                "edges": None if edges is None else [list(x) for x in edges],
                **regret(truth[config], followed),
            }
        )
    return out
