"""Every task family by name. A new family is its module (building a `task.Task`) and one
entry in `FAMILIES`; the scene-graph and text vocabularies are made of their classes.

    from vinejax.envs import registry
    plug = registry.get("plug")
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType, ModuleType

from vinejax.envs import drawer, plug
from vinejax.envs.task import Task

FAMILIES = (plug.TASK, drawer.TASK)


def index(families: tuple[Task, ...]) -> Mapping[str, Task]:
    """Families by name, checked: names unique, one table top for all (phi's on_table)."""
    by_name: dict[str, Task] = {}
    for task in families:
        if not isinstance(task, Task):
            raise TypeError(f"a task family is a task.Task, got {type(task).__name__}")
        if task.name in by_name:
            raise ValueError(f"two task families are named {task.name!r}")
        first = families[0]
        if (task.table_x, task.table_y) != (first.table_x, first.table_y):
            raise ValueError(f"task {task.name!r}'s table differs from {first.name!r}'s")
        by_name[task.name] = task
    return MappingProxyType(by_name)


_BY_NAME = index(FAMILIES)


def names() -> tuple[str, ...]:
    return tuple(_BY_NAME)


def families() -> tuple[Task, ...]:
    return tuple(_BY_NAME.values())


def get(task: str | Task | ModuleType) -> Task:
    """The Task of a name, a Task, or a task module (its `TASK`)."""
    if isinstance(task, Task):
        return task
    if isinstance(task, ModuleType) and isinstance(getattr(task, "TASK", None), Task):
        return task.TASK
    if isinstance(task, str):
        if task not in _BY_NAME:
            raise ValueError(f"unknown task {task!r}; known: {', '.join(_BY_NAME)}")
        return _BY_NAME[task]
    raise TypeError(f"not a task: {task!r}")
