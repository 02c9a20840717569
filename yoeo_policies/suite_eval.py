"""Evaluate every finished run of a ``yoeo train-suite`` directory: YOEO's actor and non-parametric policy, BC's
policy, packed per task into one :func:`evaluation.evaluate_many` call (one MuJoCo Warp batch on ``warp``).

Layout it adds to a suite directory ``OUT`` (see :mod:`yoeo_policies.suite`)::

    OUT/<run>/eval/actor.json           YOEO's parametric policy pi_phi       (EvaluationResult.to_dict()
    OUT/<run>/eval/nonparametric.json   YOEO's non-parametric policy pi~       + a "suite_eval" block: run, kind,
    OUT/<run>/eval/bc.json              the behaviour-cloning baseline         dataset, checkpoint, options)
    OUT/<run>/eval/dataset.json         the training dataset: id, sha256, size, its own D4RL-normalised score

A policy whose JSON records the same options (episodes, seed, backend, episode limit) and the same checkpoint
files is not evaluated again unless ``force``. The non-parametric policy needs its training dataset: it is loaded
from the run's dataset spec in ``OUT/suite_plan.json`` with the loader ``yoeo train-suite`` used (generated and
Minari ids, ``pack:DIR``, HDF5 files), and checked against the sha256 the checkpoint records.

    yoeo suite-evaluate runs/ --episodes 100 --backend warp
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ._io import atomic_write_json
from .checkpoint import STORAGE_DTYPES, CheckpointError, read_config, slim_checkpoint
from .checkpoint import storage_dtype as checkpoint_storage_dtype  # (storage_dtype names the arguments here)
from .config import is_count
from .data.episodes import EpisodeDataset
from .suite import PLAN_FILE, STATUS_FILE, finished_run_state
from .trainer import SNAPSHOT_DIR

EVAL_DIR = "eval"
SNAPSHOT_EVAL_DIR = "snapshot-eval"
DATASET_FILE = "dataset.json"
EVAL_FORMAT = "yoeo-suite-eval"
EVAL_VERSION = 1
#: The policies evaluated for each algorithm, in file order (``OUT/<run>/eval/<kind>.json``).
SUITE_POLICY_KINDS: dict[str, tuple[str, ...]] = {"yoeo": ("actor", "nonparametric"), "bc": ("bc",)}

DatasetLoader = Callable[[str], EpisodeDataset]


class SuiteEvalError(ValueError):
    """A suite directory, run or option that cannot be evaluated or reported; the message says what to do."""


# --------------------------------------------------------------------------------------------------- suite runs


@dataclass(frozen=True)
class SuiteRun:
    """One run of a suite directory, as ``suite.json`` and ``suite_plan.json`` describe it.

    Attributes:
        name: the run's directory name under the suite directory.
        algorithm: ``"yoeo"`` or ``"bc"``.
        dataset: the dataset spec it was trained on (``yoeo train --dataset``'s syntax).
        seed: its training seed.
        status: ``suite.json``'s status (``"complete"``, ``"time_limit"``, ...).
        run_dir: ``OUT/<name>``.
        config: its full training configuration from ``suite_plan.json`` (empty when not recorded).
        storage_dtype: ``"float32"``: the run's own checkpoint and its evaluations; ``"float16"``: its float16
            slim copy (``OUT/<name>/checkpoint-float16``, made by :meth:`cut_copy`) and that copy's evaluations
            (``OUT/<name>/eval-float16``), for publishing half-size revisions scored as they ship.
        snapshot: a policy snapshot the run wrote during training (``OUT/<name>/snapshots/<snapshot>``, float16,
            see ``snapshot_interval``) instead of its final checkpoint; its evaluations go to
            ``OUT/<name>/snapshot-eval/<snapshot>/`` (:func:`snapshots_of`).
    """

    name: str
    algorithm: str
    dataset: str
    seed: int
    status: str
    run_dir: Path
    config: dict[str, Any] = field(default_factory=dict, compare=False)
    storage_dtype: str = "float32"
    snapshot: str | None = None

    @property
    def label(self) -> str:
        """The run's name, or ``<name>@<snapshot>`` for a snapshot."""
        return self.name if self.snapshot is None else f"{self.name}@{self.snapshot}"

    @property
    def trained_checkpoint_dir(self) -> Path:
        """``OUT/<name>/checkpoint``: what training wrote."""
        return self.run_dir / "checkpoint"

    @property
    def checkpoint_dir(self) -> Path:
        """The checkpoint evaluated and published: ``OUT/<name>/checkpoint``, or ``checkpoint-float16`` (a
        snapshot's: ``OUT/<name>/snapshots/<snapshot>``)."""
        if self.snapshot is not None:
            return self.run_dir / SNAPSHOT_DIR / self.snapshot
        if self.storage_dtype == "float32":
            return self.trained_checkpoint_dir
        return self.run_dir / f"checkpoint-{self.storage_dtype}"

    @property
    def eval_dir(self) -> Path:
        """``OUT/<name>/eval`` (``eval-float16`` for the float16 copy, ``snapshot-eval/<snapshot>`` for a
        snapshot)."""
        if self.snapshot is not None:
            return self.run_dir / SNAPSHOT_EVAL_DIR / self.snapshot
        return self.run_dir / (EVAL_DIR if self.storage_dtype == "float32" else f"{EVAL_DIR}-{self.storage_dtype}")

    @property
    def checkpoint_label(self) -> str:
        """``<suite>/<name>/checkpoint``: how published copies name the full checkpoint, relative to the suite's
        parent directory (no machine's directories in shipped files)."""
        return f"{self.run_dir.parent.name}/{self.name}/checkpoint"

    @property
    def last_stage_steps(self) -> int | None:
        """The steps of the run's last stage (YOEO's stage 2, BC's one) that the evaluated checkpoint holds, as
        its ``config.json`` records them; ``None`` when unreadable."""
        try:
            training = read_config(self.checkpoint_dir).get("training") or {}
        except CheckpointError:
            return None
        steps = training.get("stage2_steps" if self.algorithm == "yoeo" else "steps")
        return None if steps is None else int(steps)

    @property
    def finished(self) -> bool:
        """The run wrote its final checkpoint (a snapshot: the snapshot exists)."""
        if self.snapshot is not None:
            return (self.checkpoint_dir / "config.json").is_file()
        return (self.trained_checkpoint_dir / "config.json").is_file() and (
            self.status == "complete" or finished_run_state(self.run_dir) is not None)

    def cut_copy(self) -> None:
        """Make (or remake, when training rewrote the checkpoint since) the float16 slim copy this run stands for;
        nothing for float32 or a snapshot (written in float16 already)."""
        if self.storage_dtype == "float32" or self.snapshot is not None:
            return
        source = read_config(self.trained_checkpoint_dir)
        try:
            copy = read_config(self.checkpoint_dir)
        except CheckpointError:
            copy = None
        current = (copy is not None and checkpoint_storage_dtype(copy) == self.storage_dtype
                   and (copy.get("full_checkpoint") or {}).get("files") == source.get("files"))
        if not current:
            slim_checkpoint(self.trained_checkpoint_dir, self.checkpoint_dir, storage_dtype=self.storage_dtype,
                            source_label=self.checkpoint_label)

    @property
    def policy_kinds(self) -> tuple[str, ...]:
        """The policies evaluated for this run (:data:`SUITE_POLICY_KINDS`)."""
        return SUITE_POLICY_KINDS[self.algorithm]

    def eval_path(self, kind: str) -> Path:
        """``OUT/<name>/eval/<kind>.json``."""
        return self.eval_dir / f"{kind}.json"


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SuiteEvalError(f"cannot read {what} {path}: {exc.strerror or exc}") from exc
    except ValueError as exc:
        raise SuiteEvalError(f"{what} {path} is not valid JSON: {exc}") from exc


def read_suite(out_dir: str | os.PathLike[str], storage_dtype: str = "float32") -> list[SuiteRun]:
    """The runs of a suite directory, in plan order (``storage_dtype``: see :class:`SuiteRun`).

    Raises:
        SuiteEvalError: no ``suite.json`` (not a ``yoeo train-suite`` directory), unreadable status files or an
            unknown storage dtype.
    """
    if storage_dtype not in STORAGE_DTYPES:
        raise SuiteEvalError(f"storage dtype must be one of {', '.join(STORAGE_DTYPES)}, got {storage_dtype!r}")
    out = Path(out_dir)
    status_path = out / STATUS_FILE
    if not out.is_dir():
        raise SuiteEvalError(f"suite directory {out} does not exist")
    if not status_path.is_file():
        raise SuiteEvalError(f"{out} is not a suite directory: {STATUS_FILE} is missing (make one with "
                             f"`yoeo train-suite ... --out {out}`)")
    status = _read_json(status_path, "suite status")
    plan_path = out / PLAN_FILE
    plan = _read_json(plan_path, "suite plan") if plan_path.is_file() else {}
    specs = {r.get("name"): r for r in plan.get("runs", []) if isinstance(r, Mapping)}
    configs = plan.get("configs") if isinstance(plan.get("configs"), Mapping) else {}
    runs_data = status.get("runs") if isinstance(status, Mapping) else None
    if not isinstance(runs_data, list):
        raise SuiteEvalError(f"{status_path} has no 'runs' list; is it a train-suite status file?")
    runs = []
    for entry in runs_data:
        if not isinstance(entry, Mapping) or not isinstance(entry.get("name"), str):
            raise SuiteEvalError(f"{status_path}: a run entry without a name: {entry!r}")
        spec = specs.get(entry["name"], {})
        algorithm = str(spec.get("algorithm", entry.get("algorithm", "yoeo")))
        if algorithm not in SUITE_POLICY_KINDS:
            raise SuiteEvalError(f"suite run {entry['name']!r}: unknown algorithm {algorithm!r}")
        runs.append(SuiteRun(
            name=entry["name"], algorithm=algorithm, dataset=str(spec.get("dataset", entry.get("dataset", ""))),
            seed=int(spec.get("seed", entry.get("seed", 0))), status=str(entry.get("status", "unknown")),
            run_dir=out / entry["name"], config=dict(configs.get(entry["name"], {})), storage_dtype=storage_dtype))
    return runs


def suite_dirs(out_dirs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]) -> list[Path]:
    """One suite directory or several, as a list of paths."""
    return [Path(out_dirs)] if isinstance(out_dirs, (str, os.PathLike)) else [Path(d) for d in out_dirs]


def snapshots_of(run: SuiteRun) -> list[SuiteRun]:
    """The policy snapshots a run wrote during training (``snapshot_interval``), in step order."""
    root = run.run_dir / SNAPSHOT_DIR
    if run.snapshot is not None or not root.is_dir():
        return []
    names = sorted(p.name for p in root.iterdir() if (p / "config.json").is_file())
    return [replace(run, snapshot=name) for name in names]


def select_runs(runs: Sequence[SuiteRun], names: Sequence[str] | None) -> tuple[list[SuiteRun], list[str]]:
    """The finished runs to work on and notes on the ones left out.

    Without ``names`` every finished run is taken and unfinished ones are noted; a named run must exist and be
    finished.

    Raises:
        SuiteEvalError: an unknown name (the message lists the suite's runs) or a named run without a checkpoint.
    """
    if names:
        by_name = {r.name: r for r in runs_named(runs, names)}
        chosen = [by_name[n] for n in dict.fromkeys(names)]
        for run in chosen:
            if not run.finished:
                raise SuiteEvalError(_unfinished(run))
        return chosen, []
    chosen = [r for r in runs if r.finished]
    notes = [f"skipped {_unfinished(r)}" for r in runs if not r.finished]
    return chosen, notes


def runs_named(runs: Sequence[SuiteRun], names: Sequence[str] | None) -> list[SuiteRun]:
    """The runs among ``runs`` (of one or more suites) whose names are in ``names``; all of them without ``names``.

    Raises:
        SuiteEvalError: a name that no run has (the message lists the runs' names).
    """
    if not names:
        return list(runs)
    known = {r.name for r in runs}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SuiteEvalError(f"unknown suite run(s) {', '.join(map(repr, unknown))}; the suite has: "
                             f"{', '.join(sorted(known)) or '(none)'}")
    wanted = set(names)
    return [r for r in runs if r.name in wanted]


def _unfinished(run: SuiteRun) -> str:
    return (f"run {run.name!r}: no checkpoint at {run.checkpoint_dir} (suite status {run.status!r}); finish its "
            "training first with `yoeo train-suite ... --resume`")


# --------------------------------------------------------------------------------------------------- options


@dataclass(frozen=True)
class EvalOptions:
    """What makes two evaluations of a policy the same: episodes, seed, the resolved backend and episode limit."""

    episodes: int
    seed: int
    backend: str
    max_episode_steps: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "seed": self.seed, "backend": self.backend,
                "max_episode_steps": self.max_episode_steps}


def _checkpoint_files(config: Mapping[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(config.get("files") or {}))


def _evaluated_files(config: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The checkpoint file sets whose evaluations hold for this checkpoint: its own files and, for a float32 slim
    copy (its networks bit for bit those of the full checkpoint it records), the full checkpoint's files. A
    float16 copy's rounded weights are scored on their own."""
    full = (config.get("full_checkpoint") or {}).get("files")
    if checkpoint_storage_dtype(config) != "float32":
        full = None
    return [_checkpoint_files(config)] + ([json.loads(json.dumps(full))] if full else [])


def read_eval(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """A policy's evaluation JSON, or ``None`` when it does not exist or is unreadable."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def is_current(payload: Mapping[str, Any] | None, options: EvalOptions,
               checkpoint_files: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> bool:
    """Whether an evaluation JSON was made with ``options`` on the checkpoint with these files (or on any of
    several file sets: a slim checkpoint and the full one it was cut from hold the same policies)."""
    if not payload:
        return False
    block = payload.get("suite_eval") or {}
    candidates = [checkpoint_files] if isinstance(checkpoint_files, Mapping) else list(checkpoint_files)
    return block.get("options") == options.to_dict() and any(block.get("checkpoint_files") == dict(c)
                                                              for c in candidates)


# --------------------------------------------------------------------------------------------------- dataset score


def _manifest_label(path: str | os.PathLike[str] | None, dataset_id: str) -> str:
    """A manifest's path from its ``datasets/`` folder on (``datasets/locomotion/hopper-medium-v0.json``), so that
    reports name it without this machine's directories; the dataset id when it has no path."""
    if not path:
        return dataset_id
    parts = Path(path).parts
    if "datasets" in parts:
        start = len(parts) - 1 - parts[::-1].index("datasets")
        return "/".join(parts[start:])
    return Path(path).name


def dataset_score(
    dataset_id: str,
    sha256: str | None,
    env_id: str | None,
    dataset: EpisodeDataset | None = None,
    other_generation: bool = False,
) -> dict[str, Any] | None:
    """The dataset's own D4RL-normalised score and where it comes from.

    The manifest's generation record when it describes exactly these data (same id and sha256), else the mean
    return of the dataset's finished episodes (all, when none finished) normalised with D4RL's reference for
    ``env_id`` (the first ``episode_steps`` steps when the reference sets them); ``None`` when neither is possible.
    ``other_generation``: without the dataset, accept the manifest's record of another generation of the data (same
    id, other sha256: the recipe run on another machine); the result then says so (``"other_generation": True``).
    """
    try:
        from .generation import find_manifest

        manifest = find_manifest(dataset_id)
    except Exception:  # noqa: BLE001 - no manifest (or an unreadable one): fall back to the data
        manifest = None
    record = getattr(manifest, "generated", None)
    if record is not None and record.minari_id == dataset_id and record.normalised_score is not None:
        same = sha256 is None or record.sha256 == sha256
        if same or (other_generation and dataset is None):
            source = f"manifest {_manifest_label(manifest.path, dataset_id)}"
            if not same:
                source += " (its recorded generation; the policies were trained on another one)"
            return {"score": float(record.normalised_score), "mean_return": float(record.mean_return),
                    "episodes": int(record.episodes), "source": source, "other_generation": not same}
    if dataset is None or env_id is None:
        return None
    from evaluation.reference import D4RL_REFERENCES

    reference = D4RL_REFERENCES.get(env_id)
    if reference is None:
        return None
    finished = [e for e in dataset.episodes if bool(e.terminations[-1] or e.truncations[-1])] or dataset.episodes
    steps = reference.episode_steps
    returns = np.array([float(np.sum(e.rewards[:steps] if steps else e.rewards)) for e in finished])
    mean = float(returns.mean())
    return {"score": reference.normalise(mean), "mean_return": mean, "episodes": len(finished),
            "source": f"computed here from the dataset's {len(finished)} finished episodes with {reference.source}"}


# --------------------------------------------------------------------------------------------------- evaluate


@dataclass
class PolicyOutcome:
    """One policy of a suite run after :func:`evaluate_suite`.

    Attributes:
        run: the run's name (``<name>@<snapshot>`` for a snapshot).
        kind: ``"actor"``, ``"nonparametric"`` or ``"bc"``.
        task: the Gymnasium id it was evaluated on.
        path: its evaluation JSON.
        status: ``"evaluated"`` or ``"skipped"`` (already evaluated with the same options).
        score: mean D4RL-normalised score over the episodes (``None`` where D4RL's score does not apply).
        mean_return: mean episode return.
    """

    run: str
    kind: str
    task: str | None
    path: Path
    status: str
    score: float | None
    mean_return: float | None


@dataclass
class SuiteEvalResult:
    """What :func:`evaluate_suite` did."""

    out_dir: Path
    options: EvalOptions
    policies: list[PolicyOutcome]
    notes: list[str]

    @property
    def evaluated(self) -> list[PolicyOutcome]:
        return [p for p in self.policies if p.status == "evaluated"]

    @property
    def skipped(self) -> list[PolicyOutcome]:
        return [p for p in self.policies if p.status == "skipped"]

    def table(self) -> str:
        """One line per policy: run, kind, task, status, score and return."""
        width = max([len(p.run) for p in self.policies] + [3])
        lines = [f"{'run':<{width}}  {'policy':<13}  {'task':<22}  {'status':<9}  {'d4rl score':>10}  {'return':>9}"]
        for p in self.policies:
            score = "-" if p.score is None else f"{p.score:.1f}"
            ret = "-" if p.mean_return is None else f"{p.mean_return:.1f}"
            lines.append(f"{p.run:<{width}}  {p.kind:<13}  {p.task or '-':<22}  {p.status:<9}  {score:>10}  "
                         f"{ret:>9}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _summary_numbers(payload: Mapping[str, Any]) -> tuple[float | None, float | None]:
    summary = payload.get("summary") or {}
    score = ((summary.get("scores") or {}).get("d4rl") or {}).get("mean")
    mean_return = (summary.get("return") or {}).get("mean")
    return (None if score is None else float(score)), (None if mean_return is None else float(mean_return))


def _outcome(run: SuiteRun, kind: str, payload: Mapping[str, Any], status: str) -> PolicyOutcome:
    score, mean_return = _summary_numbers(payload)
    return PolicyOutcome(run.label, kind, payload.get("task"), run.eval_path(kind), status, score, mean_return)


def _default_loader(spec: str) -> EpisodeDataset:
    from .cli import _load_dataset

    return _load_dataset(spec, False)


@dataclass
class _Pending:
    run: SuiteRun
    kind: str
    config: dict[str, Any]


def _stack_order(policy: Any) -> tuple[int, str]:
    """Sort key that puts policies of one ``stack_key`` next to each other, the unstackable ones last."""
    key = getattr(policy, "stack_key", None)
    return (1, "") if key is None else (0, repr(key))


def evaluate_suite(
    out_dir: str | os.PathLike[str],
    *,
    episodes: int = 100,
    backend: str = "auto",
    device: str = "auto",
    seed: int = 0,
    runs: Sequence[str] | None = None,
    force: bool = False,
    max_episode_steps: int | None = None,
    load_dataset: DatasetLoader | None = None,
    dataset_overrides: Mapping[str, str] | None = None,
    num_envs: int | None = None,
    progress: bool = True,
    storage_dtype: str = "float32",
    snapshots: bool = False,
) -> SuiteEvalResult:
    """Evaluate the policies of every finished run of a suite, one ``evaluate_many`` call per task.

    Args:
        out_dir: the ``yoeo train-suite`` directory.
        episodes: episodes per policy.
        backend: ``"auto"``, ``"warp"`` or ``"gymnasium"``.
        device: where the policies run (``"auto"``: the Warp device's CUDA device on ``warp``, else CUDA when
            available, else the CPU); on ``warp`` a CUDA device here is also the simulation's device.
        seed: episode ``i`` resets with ``seed + i``.
        runs: only these runs (each must be finished); default every finished run (unfinished ones are noted).
        force: evaluate again policies already evaluated with the same options.
        max_episode_steps: a shorter episode limit for quick runs (the scores are then not D4RL-comparable; the
            results note it).
        load_dataset: dataset spec -> episodes, for the non-parametric policies (default: ``yoeo train``'s
            loader, which takes generated and Minari ids, ``pack:DIR`` and HDF5 files).
        dataset_overrides: replacement specs for the recorded ones (``{"pack:/old/path": "pack:/new/path"}``),
            e.g. when the suite was trained on another machine.
        num_envs: gymnasium backend: sub-environments per policy.
        progress: one progress bar over all episodes of all policies.
        storage_dtype: ``"float16"`` evaluates each run's float16 slim copy, cut first where missing or stale
            (``OUT/<name>/checkpoint-float16``, results in ``eval-float16/``), for ``suite-publish
            --storage-dtype float16``.
        snapshots: also evaluate the policy snapshots each chosen run wrote during training
            (``snapshot_interval``), packed with the final policies of their task, for a learning curve
            (``yoeo suite-curve``).

    Returns:
        every selected policy with its status and score.

    Raises:
        SuiteEvalError: not a suite directory, an unknown or unfinished named run, an unreadable checkpoint, or
            a dataset that cannot be loaded or is not the one a checkpoint was trained on.
    """
    import torch
    from tqdm.auto import tqdm

    from evaluation.api import evaluate_many, policy_task_kwargs, resolve_backend

    if not is_count(episodes, 1):
        raise SuiteEvalError(f"episodes must be an integer >= 1, got {episodes!r}")
    out = Path(out_dir)
    chosen, notes = select_runs(read_suite(out, storage_dtype), runs)
    resolved = resolve_backend(backend)
    options = EvalOptions(episodes, int(seed), resolved, max_episode_steps)
    torch_device, warp_device = _devices(resolved, device, torch)
    loader = load_dataset or _default_loader
    overrides = dict(dataset_overrides or {})
    datasets: dict[str, EpisodeDataset] = {}
    digests: dict[str, str] = {}

    def dataset_for(run: SuiteRun) -> EpisodeDataset:
        spec = overrides.get(run.dataset, run.dataset)
        if spec not in datasets:
            if not spec:
                raise SuiteEvalError(f"run {run.name!r}: {PLAN_FILE} records no dataset spec; pass its dataset "
                                     "with dataset_overrides / --dataset")
            try:
                datasets[spec] = loader(spec)
            except Exception as exc:  # noqa: BLE001 - any loader failure is reported with the run and spec
                from .generation.manifest import regenerate_command

                command = regenerate_command(spec)
                make = f"make it with `{command}`" if command else "make it available"
                raise SuiteEvalError(
                    f"run {run.name!r}: cannot load its dataset {spec!r} ({type(exc).__name__}: {exc}); the "
                    f"non-parametric policy needs it: {make}, or say where it is now with --dataset "
                    f"{spec}=NEW_SPEC (dataset_overrides)") from exc
            digests[spec] = datasets[spec].sha256()
        return datasets[spec]

    targets = list(chosen) + ([s for run in chosen for s in snapshots_of(run)] if snapshots else [])
    configs: dict[str, dict[str, Any]] = {}
    for run in targets:
        try:
            run.cut_copy()
            configs[run.label] = read_config(run.checkpoint_dir)
        except (CheckpointError, ValueError) as exc:  # (ValueError: weights beyond float16's range)
            raise SuiteEvalError(f"run {run.label!r}: {exc}") from exc
    by_env: dict[str, list[SuiteRun]] = defaultdict(list)
    for run in targets:
        by_env[str(configs[run.label].get("env_id") or "")].append(run)
    if "" in by_env:
        raise SuiteEvalError(f"run(s) {', '.join(r.label for r in by_env['']) }: the checkpoint records no env_id; "
                             "evaluate them one by one with `yoeo evaluate DIR --task ID`")

    outcomes: list[PolicyOutcome] = []
    pending: dict[str, list[_Pending]] = defaultdict(list)
    for run in targets:
        config = configs[run.label]
        files = _evaluated_files(config)
        for kind in run.policy_kinds:
            existing = read_eval(run.eval_path(kind))
            if not force and is_current(existing, options, files):
                outcomes.append(_outcome(run, kind, existing, "skipped"))  # type: ignore[arg-type]
            else:
                pending[str(config["env_id"])].append(_Pending(run, kind, config))

    total = sum(len(items) for items in pending.values()) * episodes
    bar = tqdm(total=total, desc="suite-evaluate", unit="episode", disable=not progress or total == 0,
               dynamic_ncols=True, mininterval=1.0)
    try:
        # task by task: the task's datasets are loaded, all its policies share one batch, then they are released
        for env_id in sorted(by_env):
            for run in by_env[env_id]:
                if run.snapshot is None:
                    _write_dataset_info(run, configs[run.label], dataset_for, overrides)
            groups: dict[str, list[tuple[_Pending, Any]]] = defaultdict(list)
            for item in pending.get(env_id, []):
                policy = _load_policy(item, torch_device, dataset_for, digests, overrides)
                declared = policy_task_kwargs(policy, env_id)
                groups[json.dumps(declared[0] if declared else {}, sort_keys=True)].append((item, policy))
            for members in groups.values():
                # policies that stack into one batched call on warp (actors, BC) next to each other
                members.sort(key=lambda member: _stack_order(member[1]))
                named = {f"{item.run.label}/{item.kind}": policy for item, policy in members}
                done_before = bar.n

                def report(done: list[int], base: int = done_before) -> None:
                    bar.n = base + sum(done)
                    bar.refresh()

                bar.set_postfix_str(f"{env_id}: {len(named)} policies")
                results = evaluate_many(named, env_id, episodes=episodes, backend=resolved, seed=int(seed),
                                        device=warp_device, progress=False, max_episode_steps=max_episode_steps,
                                        num_envs=num_envs, on_progress=report)
                bar.n = done_before + len(named) * episodes
                bar.refresh()
                for (item, _), result in zip(members, results):
                    payload = result.to_dict()
                    payload["suite_eval"] = _suite_block(item, options)
                    atomic_write_json(item.run.eval_path(item.kind), payload)
                    outcomes.append(_outcome(item.run, item.kind, payload, "evaluated"))
            groups.clear()
            datasets.clear()
    finally:
        bar.close()
    position = {(r.label, k): i for i, r in enumerate(targets) for k in SUITE_POLICY_KINDS[r.algorithm]}
    outcomes.sort(key=lambda p: position[(p.run, p.kind)])
    return SuiteEvalResult(out, options, outcomes, notes)


def _devices(backend: str, device: str, torch: Any) -> tuple[str, str | None]:
    """The policies' torch device and the Warp device (``None`` off warp)."""
    if backend == "warp":
        from evaluation.api import warp_devices

        try:
            warp_device, on = warp_devices(None if device in ("auto", None) else str(device))
            return str(on), warp_device
        except Exception as exc:  # noqa: BLE001 - warp's own error for a bad device string
            raise SuiteEvalError(f"device {device!r} is not a Warp device ({exc}); use auto, cpu or cuda:N") from exc
    if device in ("auto", None):
        return ("cuda" if torch.cuda.is_available() else "cpu"), None
    try:
        return str(torch.device(device)), None
    except (RuntimeError, TypeError) as exc:
        raise SuiteEvalError(f"device {device!r} is not a torch device: {exc}") from exc


def _checked_dataset(item: _Pending, dataset_for: Callable[[SuiteRun], EpisodeDataset], digests: Mapping[str, str],
                     overrides: Mapping[str, str]) -> EpisodeDataset:
    dataset = dataset_for(item.run)
    spec = overrides.get(item.run.dataset, item.run.dataset)
    record = item.config.get("dataset") or {}
    if record.get("sha256") and digests[spec] != record["sha256"]:
        raise SuiteEvalError(
            f"run {item.run.name!r}: dataset {spec!r} has sha256 {digests[spec]} ({dataset.num_transitions} "
            f"transitions), but its checkpoint was trained on {record.get('id')!r} with sha256 {record['sha256']} "
            f"({record.get('num_transitions')} transitions); the non-parametric policy needs the training data")
    return dataset


def _load_policy(item: _Pending, torch_device: str, dataset_for: Callable[[SuiteRun], EpisodeDataset],
                 digests: Mapping[str, str], overrides: Mapping[str, str]) -> Any:
    from .checkpoint import DatasetRecord
    from .policies import ActorPolicy, BCPolicy, NonParametricPolicy

    directory = item.run.checkpoint_dir
    try:
        if item.kind == "bc":
            return BCPolicy.from_pretrained(directory, device=torch_device)
        if item.kind == "actor":
            return ActorPolicy.from_pretrained(directory, device=torch_device)
        dataset = _checked_dataset(item, dataset_for, digests, overrides)
        from .checkpoint import load_checkpoint

        learner, metadata = load_checkpoint(directory, device=torch_device)
        record = metadata.dataset or DatasetRecord.from_dataset(dataset)
        return NonParametricPolicy(learner, dataset, metadata=metadata, dataset_record=record)
    except CheckpointError as exc:
        raise SuiteEvalError(f"run {item.run.label!r} ({item.kind}): {exc}") from exc


def _suite_block(item: _Pending, options: EvalOptions) -> dict[str, Any]:
    return {
        "format": {"name": EVAL_FORMAT, "version": EVAL_VERSION},
        "run": item.run.name,
        "snapshot": item.run.snapshot,
        "kind": item.kind,
        "algorithm": item.run.algorithm,
        "training_seed": item.run.seed,
        "dataset_spec": item.run.dataset,
        "dataset": item.config.get("dataset"),
        "checkpoint_files": _checkpoint_files(item.config),
        "options": options.to_dict(),
    }


def _write_dataset_info(run: SuiteRun, config: Mapping[str, Any], dataset_for: Callable[[SuiteRun], EpisodeDataset],
                        overrides: Mapping[str, str]) -> None:
    """``OUT/<run>/eval/dataset.json``: the training data's identity and own score (kept while it matches)."""
    record = dict(config.get("dataset") or {})
    path = run.eval_dir / DATASET_FILE
    existing = read_eval(path)
    if (existing and existing.get("sha256") == record.get("sha256") and existing.get("id") == record.get("id")
            and existing.get("score") is not None):
        return
    env_id = config.get("env_id")
    dataset_id = str(record.get("id") or run.dataset)
    score = dataset_score(dataset_id, record.get("sha256"), env_id)
    problem = None
    if score is None:
        try:
            score = dataset_score(dataset_id, record.get("sha256"), env_id, dataset_for(run))
        except SuiteEvalError as exc:  # the policies that need the data say so; the data score stays unknown
            problem = str(exc)
    if score is not None and not math.isfinite(score["score"]):
        score = None
    atomic_write_json(path, {
        "id": dataset_id, "sha256": record.get("sha256"), "num_transitions": record.get("num_transitions"),
        "spec": overrides.get(run.dataset, run.dataset), "env_id": env_id,
        "score": None if score is None else score["score"],
        "mean_return": None if score is None else score["mean_return"],
        "episodes": None if score is None else score["episodes"],
        "source": problem if score is None else score["source"],
    })


__all__ = ["DATASET_FILE", "EVAL_DIR", "SNAPSHOT_EVAL_DIR", "EvalOptions", "PolicyOutcome", "SUITE_POLICY_KINDS", "SuiteEvalError",
           "SuiteEvalResult", "SuiteRun", "dataset_score", "evaluate_suite", "is_current", "read_eval",
           "read_suite", "runs_named", "select_runs", "snapshots_of", "suite_dirs"]
