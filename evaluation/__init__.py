"""Policy evaluation on Gymnasium tasks, batched on MuJoCo Warp or on Gymnasium's own vector envs.

``evaluate(policy, task, episodes=100, backend="auto", seed=0)`` runs ``episodes`` episodes (episode
``i`` starts from ``gym.make(task).reset(seed=seed + i)``) and returns an
:class:`~evaluation.results.EvaluationResult` with per-episode records, D4RL-normalised scores, timing
and package versions; ``evaluate_many`` packs several policies into one batch.
"""

from evaluation.api import BACKENDS, evaluate, evaluate_many, resolve_backend, table
from evaluation.policy import InvalidActionError, PolicyMismatchError
from evaluation.reference import D4RL_REFERENCES, ReferenceScore
from evaluation.results import EpisodeRecord, EvaluationResult, format_table
from evaluation.tasks import UnknownTaskError, get_task, known_tasks

__all__ = [
    "BACKENDS", "D4RL_REFERENCES", "EpisodeRecord", "EvaluationResult", "InvalidActionError",
    "PolicyMismatchError", "ReferenceScore", "UnknownTaskError", "evaluate", "evaluate_many",
    "format_table", "get_task", "known_tasks", "resolve_backend", "table",
]
