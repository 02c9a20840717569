"""Evaluation jobs: what a client asks for (:class:`JobSpec`) and what the service knows of it (:class:`JobRecord`)."""

from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Mapping


POLICY_KINDS = ("auto", "actor", "nonparametric", "bc")


class JobState(str, enum.Enum):
    """Life cycle: ``queued -> running -> done | failed | cancelled`` (``running -> queued`` after a crash)."""

    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def terminal(self) -> bool:
        """A state that never changes again."""
        return self in (JobState.DONE, JobState.FAILED, JobState.CANCELLED)

    @classmethod
    def parse(cls, text: str) -> "JobState":
        """The state named ``text``; ``ValueError`` listing the states otherwise."""
        try:
            return cls(text)
        except ValueError:
            raise ValueError(f"unknown job state {text!r}; states: {', '.join(s.value for s in cls)}") from None


class JobSpecError(ValueError):
    """A job specification with a missing, unknown or out-of-range field."""


_SPEC_FIELDS = ("policy", "policy_kind", "task", "episodes", "backend", "seed", "publish", "max_episode_steps")


@dataclass(frozen=True)
class JobSpec:
    """One evaluation to run: ``evaluate(load_policy(policy, kind=policy_kind), task, episodes, backend, seed)``.

    Attributes:
        policy: registry id (``org/name[@revision]``) or checkpoint directory, as ``load_policy`` resolves it.
        task: Gymnasium id; an alias (``"hopper"``) is turned into the id by :meth:`validated`.
        episodes: episodes to run (>= 1); episode ``i`` resets with ``seed + i``.
        backend: ``"auto"``, ``"warp"`` or ``"gymnasium"``.
        seed: evaluation seed (>= 0).
        policy_kind: ``"auto"``, ``"actor"``, ``"nonparametric"`` or ``"bc"`` (``load_policy``'s ``kind``).
        publish: attach the results to the policy's registry entry once the job is done.
        max_episode_steps: episode limit override for quick runs (scores then not comparable with D4RL's).
    """

    policy: str
    task: str
    episodes: int
    backend: str = "auto"
    seed: int = 0
    policy_kind: str = "auto"
    publish: bool = False
    max_episode_steps: int | None = None

    def validated(self) -> "JobSpec":
        """This spec with the task resolved to its Gymnasium id; :class:`JobSpecError` names a bad field."""
        if not isinstance(self.policy, str) or not self.policy.strip():
            raise JobSpecError("policy must be a non-empty registry id or checkpoint path")
        if not isinstance(self.task, str):
            raise JobSpecError(f"task must be a task name, got {type(self.task).__name__}")
        try:
            from evaluation.tasks import resolve_task_id  # MuJoCo and the task models load only when validating

            task = resolve_task_id(self.task)
        except ValueError as exc:
            raise JobSpecError(str(exc)) from None
        _check_int("episodes", self.episodes, minimum=1)
        _check_int("seed", self.seed, minimum=0)
        if self.max_episode_steps is not None:
            _check_int("max_episode_steps", self.max_episode_steps, minimum=1)
        from evaluation.api import BACKENDS

        if self.backend not in BACKENDS:
            raise JobSpecError(f"unknown backend {self.backend!r}; choose one of {', '.join(BACKENDS)}")
        if self.policy_kind not in POLICY_KINDS:
            raise JobSpecError(f"unknown policy_kind {self.policy_kind!r}; choose one of {', '.join(POLICY_KINDS)}")
        if not isinstance(self.publish, bool):
            raise JobSpecError(f"publish must be true or false, got {self.publish!r}")
        return JobSpec(policy=self.policy.strip(), task=task, episodes=self.episodes, backend=self.backend,
                       seed=self.seed, policy_kind=self.policy_kind, publish=self.publish,
                       max_episode_steps=self.max_episode_steps)

    @property
    def batch_key(self) -> tuple[str, str, int, int, int | None]:
        """Jobs with equal keys run as one ``evaluate_many`` call (one Warp batch)."""
        return (self.task, self.backend, self.seed, self.episodes, self.max_episode_steps)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "JobSpec":
        """A validated spec from JSON fields; unknown or missing fields are a :class:`JobSpecError`."""
        if not isinstance(data, Mapping):
            raise JobSpecError(f"a job must be a JSON object, got {type(data).__name__}")
        unknown = sorted(set(data) - set(_SPEC_FIELDS))
        if unknown:
            raise JobSpecError(f"unknown field(s) {', '.join(unknown)}; fields: {', '.join(_SPEC_FIELDS)}")
        missing = [name for name in ("policy", "task", "episodes") if name not in data]
        if missing:
            raise JobSpecError(f"missing field(s) {', '.join(missing)}")
        return cls(**dict(data)).validated()


def _check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            raise JobSpecError(f"{name} must be an integer, got {value!r} (write {int(value)})")
        raise JobSpecError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise JobSpecError(f"{name} must be >= {minimum}, got {value}")


@dataclass
class JobRecord:
    """A job as the store holds it.

    Attributes:
        id: job id (32 hex digits).
        spec: what to run.
        state: where it is in its life cycle.
        attempt: how many times a worker has taken it (a restart after a crash takes it again).
        episodes_done / episodes_total: progress of the current attempt (``episodes_total`` counts the
            episodes of this job only, not of the jobs packed with it).
        batch_id / batch_size: the ``evaluate_many`` call of the last attempt and how many jobs it packed.
        cancel_requested: a cancel arrived while the job was running (the worker stops it at its next check).
        result: the :class:`~evaluation.results.EvaluationResult` JSON once ``done``.
        error: why it failed or was cancelled.
        publish_status: ``None`` (not asked), ``"pending"``, ``"published as org/name@rev"`` or ``"failed: ..."``.
        created_at / started_at / finished_at: Unix times.
        worker: the worker that ran the last attempt.
        events: the job's history, oldest first (``{"at", "event", "attempt", "detail"}``).
    """

    id: str
    spec: JobSpec
    state: JobState
    attempt: int = 0
    episodes_done: int = 0
    episodes_total: int = 0
    batch_id: str | None = None
    batch_size: int | None = None
    cancel_requested: bool = False
    result: dict[str, Any] | None = None
    error: str | None = None
    publish_status: str | None = None
    created_at: float = 0.0
    started_at: float | None = None
    finished_at: float | None = None
    worker: str | None = None
    events: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self, include_result: bool = True) -> dict[str, Any]:
        """JSON-ready fields (``result`` left out of listings)."""
        out = {
            "id": self.id,
            "spec": self.spec.to_dict(),
            "state": self.state.value,
            "attempt": self.attempt,
            "progress": {"episodes_done": self.episodes_done, "episodes_total": self.episodes_total},
            "batch_id": self.batch_id,
            "batch_size": self.batch_size,
            "cancel_requested": self.cancel_requested,
            "error": self.error,
            "publish_status": self.publish_status,
            "created_at": self.created_at,
            "started_at": self.started_at,
            "finished_at": self.finished_at,
            "worker": self.worker,
        }
        if include_result:
            out["result"] = self.result
            out["events"] = list(self.events)
        return out
