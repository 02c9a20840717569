"""Score a registry's published policies again, on any backend, against the scores it recorded for them.

``yoeo suite-publish`` records, per published revision, the score of each policy kind of the published training
seed (``eval_results.json``, ``suite.seeds``) and the options it was measured with (backend, episodes, seed).
:func:`rescore_registry` loads the latest revision of every such id, evaluates the requested kinds for the same
episodes (episode ``i`` resets with ``seed + i`` on every backend), the policies of one task packed into one batch
(:func:`evaluation.evaluate_many`), and lists each new score beside the recorded one: a check of the shipped
registry on another backend or machine (warp on a GPU against the gymnasium backend's numbers, say).

    yoeo registry evaluate --kinds actor bc --backend warp --device cuda --out-json rescored.json
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

from ._io import atomic_write_json
from .text_table import text_table

#: The policy kinds each algorithm's published revision holds (``load_policy(id, kind=...)``).
ALGORITHM_KINDS: dict[str, tuple[str, ...]] = {"yoeo": ("actor", "nonparametric"), "bc": ("bc",)}
KINDS = ("actor", "nonparametric", "bc")
RESCORE_FORMAT = {"name": "yoeo-registry-rescore", "version": 1}


@dataclass(frozen=True)
class RescoredPolicy:
    """One policy of a published revision, evaluated again.

    Attributes:
        policy_id: the revision (``yoeo/hopper-medium-gen@r3``).
        kind: the policy kind evaluated (``actor``, ``nonparametric`` or ``bc``).
        task: the Gymnasium id.
        recorded: the score the revision records for this kind of its published seed (``None``: none recorded).
        recorded_backend / recorded_episodes: what that score was measured with.
        score / stderr: the new D4RL-normalised mean score and its standard error over episodes.
        mean_return: the new mean episode return.
        episodes / backend / device: what the new score was measured with.
    """

    policy_id: str
    kind: str
    task: str
    recorded: float | None
    recorded_backend: str | None
    recorded_episodes: int | None
    score: float
    stderr: float | None
    mean_return: float
    episodes: int
    backend: str
    device: str

    @property
    def difference(self) -> float | None:
        """``score - recorded``, or ``None`` without a recorded score."""
        return None if self.recorded is None else self.score - self.recorded

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "difference": self.difference}


@dataclass(frozen=True)
class RescoreReport:
    """What :func:`rescore_registry` evaluated, and what it could not (``skipped``: id and kind -> reason)."""

    registry: str
    rows: list[RescoredPolicy]
    skipped: dict[str, str]
    options: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"format": dict(RESCORE_FORMAT), "registry": self.registry, "options": dict(self.options),
                "rows": [row.to_dict() for row in self.rows], "skipped": dict(self.skipped)}

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`to_dict` as JSON atomically."""
        atomic_write_json(path, self.to_dict())

    def table(self) -> str:
        """One line per policy: recorded and new score, and their difference; then what was skipped."""
        header = ["id", "kind", "task", "recorded (backend, episodes)", "now", "difference"]
        lines = []
        for row in self.rows:
            recorded = ("-" if row.recorded is None else
                        f"{row.recorded:.1f} ({row.recorded_backend}, {row.recorded_episodes})")
            stderr = "" if row.stderr is None else f" ± {row.stderr:.1f}"
            difference = "-" if row.difference is None else f"{row.difference:+.1f}"
            lines.append([row.policy_id, row.kind, row.task, recorded, f"{row.score:.1f}{stderr}", difference])
        text = text_table(header, lines)
        text += [f"skipped {key}: {reason}" for key, reason in sorted(self.skipped.items())]
        return "\n".join(text)


def _recorded(results: dict[str, Any], kind: str) -> tuple[float | None, str | None, int | None]:
    """The published seed's recorded score of ``kind`` and the backend and episodes it was measured with."""
    suite = results.get("suite") or {}
    options = suite.get("options") or {}
    for record in suite.get("seeds") or []:
        if record.get("seed") == suite.get("published_seed") and record.get(kind) is not None:
            return float(record[kind]), options.get("backend"), options.get("episodes")
    return None, None, None


def rescore_registry(
    root: str | os.PathLike[str] | None = None,
    kinds: Sequence[str] = ("actor", "bc"),
    tasks: Sequence[str] | None = None,
    ids: Sequence[str] | None = None,
    episodes: int = 100,
    backend: str = "auto",
    seed: int = 0,
    device: str | None = None,
    progress: bool = True,
) -> RescoreReport:
    """Evaluate the ``kinds`` of the latest revision of every suite-published id of the registry at ``root``
    (default: the shipped one), optionally only those of ``tasks`` or ``ids`` (without revision).

    A policy that cannot be loaded (the non-parametric policy without its dataset, say) is skipped with the
    reason; an unknown kind, task or id is refused before anything is evaluated.

    Raises:
        ValueError: an unknown kind, an id or task the registry does not hold, or ``episodes < 1``.
    """
    from evaluation import evaluate_many, get_task
    from .registry import Registry, load_policy, shipped_registry_dir

    unknown = sorted(set(kinds) - set(KINDS))
    if unknown or not kinds:
        raise ValueError(f"unknown policy kinds {unknown or list(kinds)}; choose from {', '.join(KINDS)}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    registry_root = Path(root) if root is not None else shipped_registry_dir()
    registry = Registry(registry_root, read_only=True)
    entries = []
    for entry in registry.entries(latest_only=True):
        results = entry.read_eval_results() or {}
        block = results.get("suite_eval") or {}
        if isinstance(results.get("suite"), dict) and block.get("algorithm") in ALGORITHM_KINDS:
            entries.append((entry, results, block["algorithm"]))
    wanted_tasks = {get_task(t).env_id for t in tasks} if tasks else None
    held = {entry.id.repo_id for entry, _, _ in entries}
    missing = sorted(set(ids or ()) - held)
    if missing:
        raise ValueError(f"the registry at {registry_root} has no suite-published {', '.join(missing)}")
    if wanted_tasks is not None and not wanted_tasks & {str(r.get("task")) for _, r, _ in entries}:
        raise ValueError(f"the registry at {registry_root} has no suite-published policy for {sorted(wanted_tasks)}")

    torch_device = device if device is not None and device.startswith("cuda") else "cpu"
    by_task: dict[str, dict[str, tuple[Any, Any, str, dict[str, Any]]]] = {}
    skipped: dict[str, str] = {}
    for entry, results, algorithm in entries:
        task = str(results.get("task"))
        if (wanted_tasks is not None and task not in wanted_tasks) or (ids and entry.id.repo_id not in ids):
            continue
        revision = f"{entry.id.repo_id}@{entry.revision}"
        for kind in ALGORITHM_KINDS[algorithm]:
            if kind not in kinds:
                continue
            try:
                policy = load_policy(revision, kind=kind, device=torch_device, registry_dir=registry_root)
            except Exception as error:  # noqa: BLE001 - reported per policy; the others are still evaluated
                skipped[f"{revision} {kind}"] = f"{type(error).__name__}: {str(error).splitlines()[0]}"
                continue
            by_task.setdefault(task, {})[f"{revision} {kind}"] = (policy, entry, kind, results)

    rows = []
    for task in sorted(by_task):
        group = by_task[task]
        outcome = evaluate_many({name: p for name, (p, _, _, _) in group.items()}, task, episodes=episodes,
                                backend=backend, seed=seed, device=device, progress=progress)
        for (name, (_, entry, kind, results)), result in zip(group.items(), outcome):
            recorded, recorded_backend, recorded_episodes = _recorded(results, kind)
            stats = result.summary["scores"]["d4rl"]
            rows.append(RescoredPolicy(
                policy_id=f"{entry.id.repo_id}@{entry.revision}", kind=kind, task=task, recorded=recorded,
                recorded_backend=recorded_backend, recorded_episodes=recorded_episodes, score=float(stats["mean"]),
                stderr=None if stats.get("stderr") is None or not math.isfinite(stats["stderr"])
                else float(stats["stderr"]),
                mean_return=float(result.summary["return"]["mean"]), episodes=len(result.records),
                backend=result.backend, device=result.device))
    options = {"kinds": list(kinds), "tasks": sorted(wanted_tasks) if wanted_tasks else None,
               "ids": list(ids) if ids else None, "episodes": episodes, "backend": backend, "seed": seed}
    label = str(registry_root) if root is not None else "the shipped registry (yoeo_policies/pretrained/)"
    return RescoreReport(label, rows, skipped, options)
