"""The task protocol: a third family (tests/toy_task.py) runs rollout -> segment -> datasets
with nothing but its module and a registry entry, and no layer above the environments
names a task."""

from __future__ import annotations

import re
from pathlib import Path

import jax
import numpy as np
import pytest
import toy_task as toy

from vinejax.data import collect, datasets, segment
from vinejax.envs import drawer, plug, registry
from vinejax.scene import graph as G
from vinejax.scene import text as T

pytestmark = pytest.mark.timeout(600)

PACKAGE = Path(__file__).resolve().parents[1] / "vinejax"
TASK_MODULES = {"envs/plug.py", "envs/drawer.py", "envs/registry.py"}


@pytest.fixture
def with_toy(monkeypatch):
    """The registry with the toy family's entry added, as its one line in FAMILIES would."""
    monkeypatch.setattr(registry, "_BY_NAME", registry.index(registry.FAMILIES + (toy.TASK,)))
    return toy.TASK


def test_a_new_family_runs_rollout_segmentation_and_datasets(with_toy, tmp_path):
    task = registry.get("toy_push")
    assert task is toy.TASK and "toy_push" in registry.names()
    params = toy.make_params(threads=1)
    schedule = collect.balanced_schedule(task, 4, task.config_names)
    assert schedule.paths == ("push",)
    outcome, traj = collect.rollout(
        "toy_push", params, *schedule.rollout_inputs(jax.random.key(0)), params.max_steps, True
    )
    assert np.asarray(outcome.success).all(), np.asarray(outcome.cause)
    seg = segment.segment_batch(task, traj.obs, traj.action, traj.done, outcome.success)
    assert np.asarray(segment.recovers_plan(seg, schedule.plans, schedule.plan_lens)).all()

    record = datasets.episodes_from_rollout(task, traj, outcome, schedule.meta())
    datasets.write(tmp_path / "toy", task.name, record, {"paths": list(schedule.paths)})
    ds = datasets.load(tmp_path / "toy")
    assert ds.task is task and len(ds) == 4
    assert datasets.edge_text(ds.record, 0, 0) == "<edge> push box </edge>"
    assert T.parse_instruction(ds.episodes.instruction[0], task) == T.Instruction(
        "toy_push", ("box",)
    )
    node = T.parse_node(ds.episodes.node_tokens[0, 0])
    assert [G.CLASSES[c] for c in np.asarray(node.obj_class)[np.asarray(node.obj_valid)]] == ["box"]
    assert ("box", "on_table") in {
        (G.REFERENTS[s], G.PREDICATES[p])
        for s, p, v in zip(node.rel_subject, node.rel_predicate, node.rel_valid)
        if v
    }


def test_registry_refuses_clashing_families_and_foreign_vocabulary():
    with pytest.raises(ValueError, match="two task families are named 'plug'"):
        registry.index((plug.TASK, drawer.TASK, plug.TASK))
    moved = toy.dataclasses.replace(toy.TASK, name="moved", table_x=(-1.0, 1.0))
    with pytest.raises(ValueError, match="task 'moved''s table differs from 'plug''s"):
        registry.index((plug.TASK, moved))
    with pytest.raises(ValueError, match="unknown task 'toy_push'; known: plug, drawer"):
        registry.get("toy_push")  # not registered outside the fixture
    alien = toy.dataclasses.replace(toy.TASK, name="alien", classes=("teapot",))
    obs = np.zeros(toy.OBS_DIM, np.float32)
    with pytest.raises(ValueError, match=r"classes \['teapot'\] outside the vocabulary"):
        G.phi(alien, obs)


def test_no_layer_above_the_environments_names_a_task():
    """Per-task branches and imports of a task module live in the task modules only."""
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        if rel in TASK_MODULES:
            continue
        source = path.read_text()
        for pattern in (
            r"NAME\s*[!=]=",
            r"\.NAME\b",
            r"from vinejax\.envs import [^\n]*\b(plug|drawer)\b",
            r"import vinejax\.envs\.(plug|drawer)",
        ):
            for m in re.finditer(pattern, source):
                line = source[: m.start()].count("\n") + 1
                offenders.append(f"{rel}:{line}: {m.group(0)}")
    assert not offenders, "\n".join(offenders)
