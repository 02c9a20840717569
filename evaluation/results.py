"""Episode records, summary statistics, the terminal table and the JSON form of an evaluation."""

from __future__ import annotations

import math
import os
import platform
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Sequence

import numpy as np

from evaluation.reference import ReferenceScore


@dataclass
class EpisodeRecord:
    """One episode's outcome.

    Attributes:
        episode: index ``i`` within the evaluation; its reset is ``reset(seed=seed)``.
        seed: the reset seed (evaluation seed + ``i``).
        episode_return: sum of rewards (float64), NaN/inf steps excluded.
        length: env steps taken.
        terminated / truncated: how it ended (both False when it ended on a simulator error).
        success: the task's success flag held on at least one step (Adroit ``goal_achieved``,
            kitchen all tasks done); always False for tasks without one.
        success_steps: number of steps with the success flag on.
        nonfinite: the simulator state, observation or reward went NaN/inf (the episode ended there),
            or MuJoCo C raised a bad-qpos/qvel/qacc warning.
        overflow: a contact or constraint buffer overflowed, so contacts/constraints were dropped
            (MuJoCo Warp ``d.overflow`` capacity bits; MuJoCo C contact/constraint-full warnings).
        overflow_flags: names of all overflow bits seen (solver iteration limits included).
        horizon_returns: return over the first ``episode_steps`` steps, per reference that sets it.
    """

    episode: int
    seed: int
    episode_return: float
    length: int
    terminated: bool
    truncated: bool
    success: bool = False
    success_steps: int = 0
    nonfinite: bool = False
    overflow: bool = False
    overflow_flags: list[str] = field(default_factory=list)
    horizon_returns: dict[str, float] = field(default_factory=dict)

    @property
    def sim_error(self) -> bool:
        """The simulator misbehaved in this episode (non-finite state or dropped constraints)."""
        return self.nonfinite or self.overflow

    def scored_return(self, reference: ReferenceScore) -> float:
        """The return the reference is compared with (the horizon return when it sets one)."""
        return self.horizon_returns.get(reference.name, self.episode_return)

    def to_dict(self, references: Sequence[ReferenceScore] = ()) -> dict[str, Any]:
        """JSON-ready fields, with the normalised score per reference."""
        return {
            "episode": self.episode,
            "seed": self.seed,
            "return": self.episode_return,
            "length": self.length,
            "terminated": self.terminated,
            "truncated": self.truncated,
            "success": self.success,
            "success_steps": self.success_steps,
            "nonfinite": self.nonfinite,
            "overflow": self.overflow,
            "sim_error": self.sim_error,
            "overflow_flags": list(self.overflow_flags),
            "horizon_returns": dict(self.horizon_returns),
            "scores": {ref.name: ref.normalise(self.scored_return(ref)) for ref in references},
        }


def _stats(values: np.ndarray) -> dict[str, float | None]:
    """Mean, population std, standard error of the mean (ddof 1; None for one value), min, max."""
    n = len(values)
    return {
        "mean": float(np.mean(values)),
        "std": float(np.std(values)),
        "stderr": float(np.std(values, ddof=1) / math.sqrt(n)) if n > 1 else None,
        "min": float(np.min(values)),
        "max": float(np.max(values)),
    }


def summarise(records: Sequence[EpisodeRecord], references: Sequence[ReferenceScore]) -> dict[str, Any]:
    """Summary statistics of a list of episodes, one normalised-score block per reference."""
    returns = np.array([r.episode_return for r in records], dtype=np.float64)
    scores = {}
    for ref in references:
        scored = np.array([r.scored_return(ref) for r in records], dtype=np.float64)
        scores[ref.name] = {
            **_stats(100.0 * (scored - ref.min_return) / (ref.max_return - ref.min_return)),
            "reference": ref.to_dict(),
        }
    return {
        "episodes": len(records),
        "return": _stats(returns),
        "length": _stats(np.array([r.length for r in records], dtype=np.float64)),
        "success_rate": float(np.mean([r.success for r in records])),
        "terminated": int(sum(r.terminated for r in records)),
        "nonfinite_episodes": int(sum(r.nonfinite for r in records)),
        "overflow_episodes": int(sum(r.overflow for r in records)),
        "scores": scores,
    }


def package_versions() -> dict[str, str]:
    """Versions of the packages that decide the numbers."""
    versions = {"python": platform.python_version()}
    for dist in ("numpy", "torch", "gymnasium", "gymnasium-robotics", "mujoco", "mujoco-warp",
                 "warp-lang"):  # fmt: skip
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = "not installed"
    from yoeo_policies._version import package_version

    versions["yoeo-policies"] = package_version()
    return versions


@dataclass
class EvaluationResult:
    """Everything one policy's evaluation on one task produced.

    Attributes:
        task: Gymnasium id.
        policy: the policy's name.
        backend: ``"warp"`` or ``"gymnasium"``.
        device: where the simulation ran (``"cuda:0"``, ``"cpu"``, ``"cpu x16 processes"``).
        seed: evaluation seed; episode ``i`` resets with ``seed + i``.
        max_episode_steps: episode limit used (the task's unless overridden).
        records: one per episode, in episode order.
        references: reference returns the scores use (D4RL first, then the dataset's).
        timing: ``init_s`` (model upload, kernel compile/load, graph capture, worker start-up),
            ``run_s`` (resets and the rollout), ``total_s``; shared by all policies of a packed run.
        packed_policies: how many policies shared the simulation batch.
        config: backend details (graph capture, worlds, worker processes, ...).
        versions: package versions.
        notes: anything a reader must know to compare the numbers.
        env_kwargs: the env's ``gym.make`` keyword arguments (kitchen: ``tasks_to_complete``).
        not_applicable: references whose normalisation does not apply to this evaluation, with the
            reason (kitchen with tasks other than D4RL's four: ``{"d4rl": ...}``); they have no score.
    """

    task: str
    policy: str
    backend: str
    device: str
    seed: int
    max_episode_steps: int
    records: list[EpisodeRecord]
    references: list[ReferenceScore]
    timing: dict[str, float]
    packed_policies: int = 1
    config: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=package_versions)
    notes: list[str] = field(default_factory=list)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    not_applicable: dict[str, str] = field(default_factory=dict)

    @property
    def task_label(self) -> str:
        """The task id with its env keyword arguments, when it has any."""
        if not self.env_kwargs:
            return self.task
        return f"{self.task} ({', '.join(f'{k}={v!r}' for k, v in self.env_kwargs.items())})"

    @property
    def summary(self) -> dict[str, Any]:
        """Summary statistics (see :func:`summarise`)."""
        return summarise(self.records, self.references)

    def score(self, reference: str = "d4rl") -> float:
        """Mean normalised score under the named reference.

        Raises:
            ValueError: the reference does not apply to this evaluation (:attr:`not_applicable`).
            KeyError: no reference of that name.
        """
        if reference in self.not_applicable:
            raise ValueError(f"no {reference} score for this evaluation: {self.not_applicable[reference]}")
        scores = self.summary["scores"]
        if reference not in scores:
            raise KeyError(f"no reference {reference!r} in this evaluation; it has {sorted(scores)}")
        return float(scores[reference]["mean"])

    def to_dict(self) -> dict[str, Any]:
        """The JSON-serialisable form (finite floats only)."""
        return {
            "task": self.task,
            "env_kwargs": dict(self.env_kwargs),
            "policy": self.policy,
            "backend": self.backend,
            "device": self.device,
            "seed": self.seed,
            "max_episode_steps": self.max_episode_steps,
            "packed_policies": self.packed_policies,
            "timing": dict(self.timing),
            "config": dict(self.config),
            "versions": dict(self.versions),
            "notes": list(self.notes),
            "scores_not_applicable": dict(self.not_applicable),
            "summary": self.summary,
            "episodes": [r.to_dict(self.references) for r in self.records],
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`to_dict` as JSON atomically."""
        from yoeo_policies._io import atomic_write_json

        atomic_write_json(path, self.to_dict())

    def table(self) -> str:
        """A readable summary for the terminal."""
        return format_table([self])


def _pm(stats: dict[str, float | None], digits: int = 1) -> str:
    stderr = stats["stderr"]
    se = f" ± {stderr:.{digits}f}" if stderr is not None else ""
    return f"{stats['mean']:.{digits}f}{se} (std {stats['std']:.{digits}f})"


def format_table(results: Sequence[EvaluationResult]) -> str:
    """One line per policy (all on the same task and backend), with the shared context above."""
    if not results:
        return "(no results)"
    first = results[0]
    ref_names = [ref.name for ref in first.references]
    timing = first.timing
    lines = [
        f"{first.task_label}  backend={first.backend}  device={first.device}  episodes={len(first.records)}  "
        f"seed={first.seed}  max_steps={first.max_episode_steps}",
        f"time: init {timing.get('init_s', 0.0):.2f} s, run {timing.get('run_s', 0.0):.2f} s"
        + (f" (shared by {first.packed_policies} packed policies)" if first.packed_policies > 1 else ""),
    ]
    header = ["policy", "return (mean ± stderr)", *[f"{name} score" for name in ref_names],
              "length", "success", "sim errors"]  # fmt: skip
    rows = []
    for res in results:
        s = res.summary
        errors = s["nonfinite_episodes"] + s["overflow_episodes"]
        rows.append([
            res.policy,
            _pm(s["return"]),
            *[_pm(s["scores"][name]) for name in ref_names],
            f"{s['length']['mean']:.1f}",
            f"{100 * s['success_rate']:.0f}%",
            f"{errors}" if not errors else f"{errors} (nan {s['nonfinite_episodes']}, overflow {s['overflow_episodes']})",
        ])
    widths = [max(len(str(row[i])) for row in [header, *rows]) for i in range(len(header))]
    lines.append("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    lines.append("  ".join("-" * w for w in widths))
    lines.extend("  ".join(str(c).ljust(w) for c, w in zip(row, widths)) for row in rows)
    for ref in first.references:
        steps = f", first {ref.episode_steps} steps of each episode" if ref.episode_steps else ""
        lines.append(f"{ref.name} score = 100*(R - {ref.min_return:g})/({ref.max_return:g} - {ref.min_return:g})"
                     f" [{ref.source}{steps}]")
    lines.extend(f"note: {note}" for note in first.notes)
    return "\n".join(lines)
