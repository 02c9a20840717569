"""Registry of evaluation tasks: Gymnasium id -> task class, imported on first use."""

from __future__ import annotations

import importlib
from functools import cache
from typing import Any

from evaluation.reference import D4RL_REFERENCES
from evaluation.tasks.base import ResetSample, Sim, Task, TaskState, Transition, WarpSizes

__all__ = [
    "ResetSample", "Sim", "Task", "TaskState", "Transition", "WarpSizes",
    "TASKS", "ALIASES", "UnknownTaskError", "get_task", "known_tasks", "resolve_task_id", "task_class",
]

TASKS: dict[str, str] = {
    "Hopper-v5": "evaluation.tasks.hopper:Hopper",
    "HalfCheetah-v5": "evaluation.tasks.half_cheetah:HalfCheetah",
    "Walker2d-v5": "evaluation.tasks.walker2d:Walker2d",
    "AdroitHandPen-v1": "evaluation.tasks.adroit_pen:AdroitHandPen",
    "AdroitHandDoor-v1": "evaluation.tasks.adroit_door:AdroitHandDoor",
    "AdroitHandHammer-v1": "evaluation.tasks.adroit_hammer:AdroitHandHammer",
    "AdroitHandRelocate-v1": "evaluation.tasks.adroit_relocate:AdroitHandRelocate",
    "FrankaKitchen-v1": "evaluation.tasks.franka_kitchen:FrankaKitchen",
}
"""Gymnasium id -> ``"module:Class"`` of its task definition."""
TASKS["FrankaKitchen-v1"] = "evaluation.tasks.kitchen:FrankaKitchen"  # the kitchen task lives in kitchen.py

ALIASES: dict[str, str] = {
    "hopper": "Hopper-v5",
    "halfcheetah": "HalfCheetah-v5",
    "walker2d": "Walker2d-v5",
    "pen": "AdroitHandPen-v1",
    "door": "AdroitHandDoor-v1",
    "hammer": "AdroitHandHammer-v1",
    "relocate": "AdroitHandRelocate-v1",
    "kitchen": "FrankaKitchen-v1",
}
"""Short names (D4RL's environment names) -> Gymnasium id."""

assert set(TASKS) == set(D4RL_REFERENCES) == set(ALIASES.values())


class UnknownTaskError(ValueError):
    """A task name that is neither a known Gymnasium id nor an alias."""


def known_tasks() -> list[str]:
    """The Gymnasium ids of all registered tasks."""
    return list(TASKS)


def resolve_task_id(name: str) -> str:
    """The Gymnasium id for ``name`` (an id, case-insensitively, or a short alias)."""
    if name in TASKS:
        return name
    by_lower = {key.lower(): key for key in TASKS} | ALIASES
    key = name.strip().lower()
    if key in by_lower:
        return by_lower[key]
    listing = ", ".join(f"{task_id} ({alias})" for alias, task_id in ALIASES.items())
    raise UnknownTaskError(f"unknown task {name!r}; known tasks: {listing}")


@cache
def _task_class(task_id: str) -> type[Task]:
    module_name, class_name = TASKS[task_id].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        raise NotImplementedError(
            f"task {task_id} has reference scores but no task definition yet ({module_name})"
        ) from exc
    return getattr(module, class_name)


def task_class(task: str) -> type[Task]:
    """The :class:`Task` subclass for a name (Gymnasium id or alias)."""
    return _task_class(resolve_task_id(task))


def get_task(task: str | Task, **kwargs: Any) -> Task:
    """The task for a name (Gymnasium id or alias) or a :class:`Task` instance passed through.

    ``kwargs`` are the env's ``gym.make`` keyword arguments the task takes (``Task.env_kwarg_names``,
    e.g. ``get_task("kitchen", tasks_to_complete=["microwave", "kettle"])``).

    Raises:
        UnknownTaskError: an unknown name.
        ValueError: keyword arguments the task does not take, or with a ``Task`` instance.
    """
    if isinstance(task, Task):
        if kwargs:
            raise ValueError(f"task keyword arguments {sorted(kwargs)} need a task name, not a {type(task).__name__} "
                             "instance (configure the instance instead)")
        return task
    if not isinstance(task, str):
        raise TypeError(f"task must be a task name or a Task, got {type(task).__name__}")
    cls = task_class(task)
    unknown = sorted(set(kwargs) - set(cls.env_kwarg_names))
    if unknown:
        takes = f"takes only {list(cls.env_kwarg_names)}" if cls.env_kwarg_names else "takes none"
        raise ValueError(f"task {cls.env_id} does not take keyword argument(s) {unknown}; it {takes}")
    return cls(**kwargs)
