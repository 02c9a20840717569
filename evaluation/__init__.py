"""Policy evaluation on Gymnasium tasks, batched on MuJoCo Warp or on Gymnasium's own vector envs.

``evaluate(policy, task, episodes=100, backend="auto", seed=0)`` runs ``episodes`` episodes (episode
``i`` starts from ``gym.make(task).reset(seed=seed + i)``) and returns an
:class:`~evaluation.results.EvaluationResult` with per-episode records, D4RL-normalised scores, timing
and package versions; ``evaluate_many`` packs several policies into one batch.
"""

from __future__ import annotations

import importlib
from typing import Any

# names -> the module that defines them; imported on first use, so that ``import evaluation`` (and the ``yoeo``
# command line, which reads a few constants from here) does not load MuJoCo, Warp and the task models
_EXPORTS = {
    "BACKENDS": "evaluation.api", "evaluate": "evaluation.api", "evaluate_many": "evaluation.api",
    "resolve_backend": "evaluation.api", "table": "evaluation.api",
    "InvalidActionError": "evaluation.policy", "PolicyMismatchError": "evaluation.policy",
    "D4RL_REFERENCES": "evaluation.reference", "ReferenceScore": "evaluation.reference",
    "EpisodeRecord": "evaluation.results", "EvaluationResult": "evaluation.results",
    "format_table": "evaluation.results",
    "UnknownTaskError": "evaluation.tasks", "get_task": "evaluation.tasks", "known_tasks": "evaluation.tasks",
}


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'evaluation' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


__all__ = [
    "BACKENDS", "D4RL_REFERENCES", "EpisodeRecord", "EvaluationResult", "InvalidActionError",
    "PolicyMismatchError", "ReferenceScore", "UnknownTaskError", "evaluate", "evaluate_many",
    "format_table", "get_task", "known_tasks", "resolve_backend", "table",
]
