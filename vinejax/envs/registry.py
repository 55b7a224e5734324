"""Every task family by name. A new family is its module (building a `task.Task`) and one
line in `_FAMILIES`; the scene-graph vocabulary is made of the classes of these.

    from vinejax.envs import registry
    plug = registry.get("plug")
"""

from __future__ import annotations

from types import ModuleType

from vinejax.envs import drawer, plug
from vinejax.envs.task import Task

_FAMILIES = (plug.TASK, drawer.TASK)

_TASKS: dict[str, Task] = {}


def register(task: Task) -> Task:
    """Add a task family (a second one of the same name is an error)."""
    if not isinstance(task, Task):
        raise TypeError(f"register takes a task.Task, got {type(task).__name__}")
    if task.name in _TASKS and _TASKS[task.name] is not task:
        raise ValueError(f"a task named {task.name!r} is already registered")
    first = next(iter(_TASKS.values()), None)
    if first is not None and (task.table_x, task.table_y) != (first.table_x, first.table_y):
        raise ValueError(f"task {task.name!r}'s table differs from {first.name!r}'s: one table")
    _TASKS[task.name] = task
    return task


for _task in _FAMILIES:
    register(_task)


def names() -> tuple[str, ...]:
    return tuple(_TASKS)


def families() -> tuple[Task, ...]:
    """The families of the vocabulary, in its order (tasks registered later are not in it)."""
    return _FAMILIES


def get(task: str | Task | ModuleType) -> Task:
    """The Task of a name, a Task, or a task module (its `TASK`)."""
    if isinstance(task, Task):
        return task
    if isinstance(task, ModuleType) and isinstance(getattr(task, "TASK", None), Task):
        return task.TASK
    if isinstance(task, str):
        if task not in _TASKS:
            raise ValueError(f"unknown task {task!r}; known: {', '.join(_TASKS)}")
        return _TASKS[task]
    raise TypeError(f"not a task: {task!r}")
