"""Planning with a trained System 2 model: which path a search's plan follows, its true
success (level-1 ground truth, `eval.truth`) and its regret against the configuration's
best path.

A plan follows a path of its configuration when its edges, read from the root node, are
that path's plan followed by `<done>`; its true success is then the table's. Any other
plan (an order or socket the task does not list, or an incomplete plan) is executed as
it stands by the scripted operators from fresh episodes (`ground_truth.plan_rates`,
`simulate_off_path`); a plan whose edges do not parse, or longer than the operators'
plan slots, succeeds with 0.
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


def regret(paths: dict, followed: str | None, success: float | None = None) -> dict:
    """{"path", "success", "best_path", "best_success", "regret"} of one plan; success:
    the plan's own where it follows no path (default 0)."""
    best = max(paths, key=lambda p: path_success(paths[p]))
    if followed is not None:
        success = path_success(paths[followed])
    success = 0.0 if success is None else success
    top = path_success(paths[best])
    return {
        "path": followed,
        "success": success,
        "best_path": best,
        "best_success": top,
        "regret": top - success,
    }


def regret_floor(paths: dict, draws: int = 4000, seed: int = 0) -> float:
    """The mean regret of always taking the table's best path, scored against tables drawn
    again with the same n (each path's successes ~ Binomial(n, its rate)).

    The best of several noisy rates is biased up, so even the truly best choice scores a
    regret against the table; this is how much of a measured regret the table's own
    noise can explain (it shrinks as 1 / sqrt(n))."""
    n = np.array([r["n"] for r in paths.values()])
    p = np.array([path_success(r) for r in paths.values()])
    again = np.random.default_rng(seed).binomial(n, p, size=(draws, len(p))) / n
    return float(np.mean(again.max(1) - again[:, int(np.argmax(p))]))


def simulate_off_path(task, params, rows: list[dict], truth: dict, n: int, key) -> list[dict]:
    """rows (`plan_rows`) with the true success of every parsed plan that follows no path
    measured by executing it (n episodes per distinct plan and configuration, `<done>`
    dropped); "success_n" is the episodes behind each row's success (the table's n)."""
    from vinejax.data import ground_truth

    def executable(r):
        plan = tuple(tuple(e) for e in r["edges"] if e[0] != text.DONE)
        return plan if len(plan) <= ground_truth.plan_slots(task, r["config"]) else None

    todo: dict = {}
    for r in rows:
        if r["path"] is None and r["edges"] is not None and executable(r) is not None:
            todo.setdefault(r["config"], set()).add(executable(r))
    measured = {}
    for i, (config, plans) in enumerate(sorted(todo.items())):
        plans = sorted(plans)
        rates = ground_truth.plan_rates(
            task, params, config, [list(p) for p in plans], n, jax.random.fold_in(key, i)
        )
        measured.update({(config, p): rate for p, rate in zip(plans, rates)})
    out = []
    for r in rows:
        r = dict(r)
        if r["path"] is not None:
            r["success_n"] = truth[r["config"]][r["path"]]["n"]
        elif r["edges"] is not None and executable(r) is not None:
            rate = measured[(r["config"], executable(r))]
            r.update(regret(truth[r["config"]], None, rate.p), success_n=rate.n)
        else:
            r["success_n"] = 0
        out.append(r)
    return out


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
