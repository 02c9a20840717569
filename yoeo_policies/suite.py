"""Several offline training runs (YOEO or BC, any datasets and seeds) advanced in turn in one process.

One YOEO step at the paper's batch size is far too small to fill a GPU: its kernels are latency-bound. A suite
gives every run its own CUDA stream and advances the runs round-robin, ``chunk_steps`` steps at a time, so that the
kernels of different runs can execute at the same time; on the CPU the runs simply take turns. Each run is an
ordinary run directory (``OUT/<name>/``, the same as ``yoeo train --out``): resume points, metric CSVs,
diagnostics and the final checkpoint. The suite writes ``OUT/suite_plan.json`` (the plan, every run's full config)
and ``OUT/suite.json`` (each run's status, steps, timings and rate) next to them.

Every run draws its training randomness (batch indices, quantile fractions, regulariser actions) from a generator
of its own (:func:`~yoeo_policies.trainer.training_generator`), registered with its CUDA graph, so a run's draws are
those it would make alone, whatever runs beside it. (Drawing from the device's shared default generator, runs
replayed at once on their own streams repeated each other's numbers under torch 2.11: ``bench/graph_rng_race.py``.)
On the CPU each run's default random state is also swapped in around its chunks, so a run of a suite is bit for bit
the run ``yoeo train`` would do alone; on CUDA the kernels are not bit-reproducible, but the draws are the run's.

    yoeo train-suite plan.json --out runs/ --time-limit 540          # stops cleanly, writes resume points
    yoeo train-suite plan.json --out runs/ --time-limit 540 --resume # continues every unfinished run
    yoeo train-suite plan.json --out runs/ --finish-by 480 --time-limit 580  # a wall-clock training budget
    yoeo train-suite --out runs/ --resume                            # the plan recorded in runs/suite_plan.json
"""

from __future__ import annotations

import contextlib
import json
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Mapping, Sequence

import torch
from tqdm.auto import tqdm

from ._io import atomic_write_json
from .bc import BCConfig, BCRun
from .config import YOEOConfig, merge_overrides
from .data.episodes import EpisodeDataset
from .resume import resume_path
from .trainer import (DEFAULT_CHECKPOINT_INTERVAL_S, STOP_COMPLETE, STOP_TIME_LIMIT, CallLimits, YOEORun, check_limits,
                      resolve_device)

PLAN_FORMAT = "yoeo-train-suite"
PLAN_VERSION = 1
PLAN_FILE = "suite_plan.json"
STATUS_FILE = "suite.json"
#: what :func:`train_suite` records in ``PLAN_FILE`` beside the plan itself (the plan alone is read back from it)
RECORD_FIELDS = ("device", "configs")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")

Algorithm = Literal["yoeo", "bc"]


class SuitePlanError(ValueError):
    """A suite plan that cannot run; the message names the run and the field."""


@dataclass
class SuiteRunSpec:
    """One run of a suite.

    Attributes:
        name: its directory under the suite's out dir (letters, digits, ``.``, ``_``, ``-``).
        dataset: what ``yoeo train --dataset`` takes: a generated or Minari id, ``pack:DIR``, an HDF5 file, ...
        algorithm: ``"yoeo"`` or ``"bc"``.
        seed: the run's seed (overrides ``config["seed"]``).
        config: fields of :class:`~yoeo_policies.config.YOEOConfig` / :class:`~yoeo_policies.bc.BCConfig` to
            change from the paper's defaults for the dataset (nested dicts for nested configs).
        env_id: the Gymnasium id the policies are for (default: the dataset's).
    """

    name: str
    dataset: str
    algorithm: Algorithm = "yoeo"
    seed: int = 0
    config: dict[str, Any] = field(default_factory=dict)
    env_id: str | None = None

    def build_config(self, dataset_id: str) -> YOEOConfig | BCConfig:
        """The run's full configuration (``SuitePlanError`` naming the run on a bad field)."""
        try:
            if self.algorithm == "bc":
                base = BCConfig(seed=self.seed).to_dict()
                return BCConfig.from_dict(merge_overrides(base, {**self.config, "seed": self.seed}))
            base = YOEOConfig.for_dataset(dataset_id, seed=self.seed).to_dict()
            return YOEOConfig.from_dict(merge_overrides(base, {**self.config, "seed": self.seed}))
        except (TypeError, ValueError) as exc:
            raise SuitePlanError(f"suite run {self.name!r}: invalid config: {exc}") from exc


@dataclass
class SuitePlan:
    """The runs of a suite and how they are interleaved.

    Attributes:
        runs: the runs, in the order they take turns.
        chunk_steps: steps a run takes before the next one's turn.
    """

    runs: list[SuiteRunSpec]
    chunk_steps: int = 200

    def __post_init__(self) -> None:
        self.runs = [r if isinstance(r, SuiteRunSpec) else _spec_from_dict(r, i) for i, r in enumerate(self.runs)]
        self.validate()

    def validate(self) -> None:
        """Raise :class:`SuitePlanError` naming the first problem."""
        if not self.runs:
            raise SuitePlanError("a suite plan needs at least one run")
        if not (isinstance(self.chunk_steps, int) and self.chunk_steps >= 1):
            raise SuitePlanError(f"chunk_steps must be an integer >= 1, got {self.chunk_steps!r}")
        seen: set[str] = set()
        for run in self.runs:
            if not isinstance(run.name, str) or not _NAME.match(run.name):
                raise SuitePlanError(f"suite run name {run.name!r} must be 1-128 letters, digits, '.', '_' or '-' "
                                     "and start with a letter or digit (it names a directory)")
            if run.name in seen:
                raise SuitePlanError(f"two suite runs are named {run.name!r}; names must be unique")
            seen.add(run.name)
            if run.algorithm not in ("yoeo", "bc"):
                raise SuitePlanError(f"suite run {run.name!r}: algorithm must be 'yoeo' or 'bc', got "
                                     f"{run.algorithm!r}")
            if not isinstance(run.dataset, str) or not run.dataset:
                raise SuitePlanError(f"suite run {run.name!r}: dataset must be a non-empty string")
            if not isinstance(run.seed, int) or isinstance(run.seed, bool):
                raise SuitePlanError(f"suite run {run.name!r}: seed must be an integer, got {run.seed!r}")
            if not isinstance(run.config, dict):
                raise SuitePlanError(f"suite run {run.name!r}: config must be a mapping of config fields")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, with the format name and version."""
        return {"format": {"name": PLAN_FORMAT, "version": PLAN_VERSION}, "chunk_steps": self.chunk_steps,
                "runs": [asdict(r) for r in self.runs]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SuitePlan":
        """Inverse of :meth:`to_dict`; the ``format`` entry is optional in hand-written plans. A plan with its
        format entry may also hold what a suite records beside it (:data:`RECORD_FIELDS`, as ``OUT/suite_plan.json``
        does); those are not part of the plan and are left out."""
        if not isinstance(data, Mapping):
            raise SuitePlanError("a suite plan is a JSON object with a 'runs' list")
        fmt = data.get("format")
        if fmt is not None and (not isinstance(fmt, Mapping) or fmt.get("name") != PLAN_FORMAT
                                or fmt.get("version") != PLAN_VERSION):
            raise SuitePlanError(f"not a {PLAN_FORMAT} v{PLAN_VERSION} plan: format {fmt!r}")
        unknown = set(data) - {"format", "chunk_steps", "runs"} - (set(RECORD_FIELDS) if fmt is not None else set())
        if unknown:
            raise SuitePlanError(f"unknown suite plan field(s) {sorted(unknown)}; known: chunk_steps, runs")
        if not isinstance(data.get("runs"), list):
            raise SuitePlanError("a suite plan needs a 'runs' list")
        return cls(runs=list(data["runs"]), chunk_steps=data.get("chunk_steps", 200))


def read_plan(path: str | Path) -> SuitePlan:
    """The suite plan in the JSON file ``path``: a hand-written plan, or a suite's recorded ``suite_plan.json``.

    Raises :class:`SuitePlanError` naming the file when it cannot be read or is not a plan.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise SuitePlanError(f"cannot read the suite plan {path}: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise SuitePlanError(f"{path} is not valid JSON: {exc}") from exc
    try:
        return SuitePlan.from_dict(data)
    except SuitePlanError as exc:
        raise SuitePlanError(f"{path}: {exc}") from exc


def recorded_plan(out_dir: str | Path) -> SuitePlan:
    """The plan that :func:`train_suite` recorded in ``out_dir`` (``suite_plan.json``), to continue that suite
    without its original plan file. Raises :class:`SuitePlanError` when ``out_dir`` has none."""
    path = Path(out_dir) / PLAN_FILE
    if not path.is_file():
        raise SuitePlanError(f"{out_dir} has no recorded suite plan ({PLAN_FILE}): it is not a suite directory, "
                             "or its suite never started; give the plan file")
    return read_plan(path)


@dataclass
class SuiteRunStatus:
    """Where one run of a suite stands after a call.

    ``seconds`` are the run's own timings (``{stage}_seconds``, over all calls): the time of its own turns. On
    CUDA, where a turn only queues its steps on the run's stream and other runs' turns overlap them on the device,
    they understate what the stage took. ``wall_seconds`` are this call's wall-clock span of each stage that ran
    in it, from the start of its first turn to the end of its last (other runs' turns in between included; a
    finished stage's last turn waits for its stream), which is what it took beside the other runs.
    """

    name: str
    algorithm: str
    dataset: str
    seed: int
    status: str  # "complete", "time_limit" or "step_limit"
    steps: dict[str, int]
    totals: dict[str, int]
    seconds: dict[str, float]
    out_dir: str
    resume_point: str | None
    ended_early: bool = False  # finish_by ended its last stage before the planned steps (totals are what ran)
    wall_seconds: dict[str, float] = field(default_factory=dict)


@dataclass
class SuiteResult:
    """What :func:`train_suite` did: every run's status and the call's wall time and aggregate rate."""

    out_dir: Path
    runs: list[SuiteRunStatus]
    stop_reason: str
    wall_seconds: float
    steps_this_call: int
    device: str

    @property
    def finished(self) -> bool:
        """Whether every run of the plan has written its final checkpoint."""
        return all(r.status == STOP_COMPLETE for r in self.runs)

    def to_dict(self) -> dict[str, Any]:
        return {"out_dir": str(self.out_dir), "stop_reason": self.stop_reason, "finished": self.finished,
                "device": self.device, "wall_seconds": self.wall_seconds, "steps_this_call": self.steps_this_call,
                "steps_per_second": self.steps_this_call / self.wall_seconds if self.wall_seconds > 0 else None,
                "runs": [asdict(r) for r in self.runs]}


DatasetLoader = Callable[[str], EpisodeDataset]
SpacesFor = Callable[[EpisodeDataset, str | None], tuple[Any, Any]]


def train_suite(
    plan: SuitePlan,
    out_dir: str | Path,
    device: str | torch.device | None = "auto",
    *,
    load_dataset: DatasetLoader,
    spaces_for: SpacesFor | None = None,
    time_limit_s: float | None = None,
    finish_by_s: float | None = None,
    resume: bool = False,
    overwrite: bool = False,
    checkpoint_interval_s: float = DEFAULT_CHECKPOINT_INTERVAL_S,
    stop_after_steps: int | None = None,
    progress: bool = True,
) -> SuiteResult:
    """Train every run of ``plan`` in this process, in turns of ``plan.chunk_steps`` steps.

    Args:
        plan: the runs.
        out_dir: the suite directory; run ``name`` lives in ``out_dir/name``.
        device: the training device of every run.
        load_dataset: turns a run's ``dataset`` string into episodes (each distinct string is loaded once).
        spaces_for: ``(dataset, env_id) -> (observation_space, action_space)`` recorded in the checkpoints;
            ``None`` records none.
        time_limit_s: stop after this many wall seconds of this call: every unfinished run writes its resume
            point. Leave a margin for the final diagnostics and checkpoints of runs that may finish.
        finish_by_s: a training budget: after this many wall seconds of this call, every run in its last stage
            (YOEO's stage 2, BC) that has done a step of it ends the stage there and finishes (diagnostics and
            checkpoint; its config and ``train_config.json`` record the steps that ran, ``suite.json`` marks it
            ``ended_early``); every other unfinished run stops with a resume point, as at the time limit. Leave
            ``time_limit_s`` a margin above it for the diagnostics.
        resume: continue the runs that have a resume point (the others start; finished ones are reported).
        overwrite: discard unfinished runs' resume points and start them again.
        checkpoint_interval_s: wall seconds between resume points of all runs.
        stop_after_steps: stop, as the time limit does, after this many steps of this call over all runs.
        progress: one progress bar over all runs' steps.

    Raises:
        SuitePlanError: a bad plan or config (before anything is loaded or written); and what
            :class:`~yoeo_policies.trainer.YOEORun` / :class:`~yoeo_policies.bc.BCRun` raise.
    """
    started = time.perf_counter()
    check_limits(out_dir, time_limit_s, checkpoint_interval_s, stop_after_steps)
    if finish_by_s is not None and not finish_by_s >= 0:
        raise ValueError(f"finish_by_s must be >= 0 seconds, got {finish_by_s}")
    if finish_by_s is not None and time_limit_s is not None and finish_by_s >= time_limit_s:
        raise ValueError(f"finish_by_s ({finish_by_s} s) must come before time_limit_s ({time_limit_s} s): the runs "
                         "it ends need time for their diagnostics and checkpoints")
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other")
    plan.validate()
    device = resolve_device(device)
    out = Path(out_dir)
    datasets: dict[str, EpisodeDataset] = {}
    for spec in plan.runs:
        if spec.dataset not in datasets:
            datasets[spec.dataset] = load_dataset(spec.dataset)
    configs = {spec.name: spec.build_config(datasets[spec.dataset].dataset_id) for spec in plan.runs}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / PLAN_FILE, {**plan.to_dict(), "device": str(device),
                                        "configs": {name: c.to_dict() for name, c in configs.items()}})

    members = [_Member.open(spec, datasets[spec.dataset], configs[spec.name], out, device, spaces_for,
                            resume, overwrite) for spec in plan.runs]
    active = [m for m in members if m.run is not None and not m.run.done]
    total = sum(m.total_steps for m in members)
    bar = tqdm(total=total, initial=sum(m.steps_done for m in members), desc="suite", unit="step",
               disable=not progress, dynamic_ncols=True, mininterval=1.0)
    limits = CallLimits(time_limit_s, stop_after_steps, started)
    finish_at = None if finish_by_s is None else started + finish_by_s
    next_save = time.perf_counter() + checkpoint_interval_s
    reason = STOP_COMPLETE
    steps_this_call = 0
    try:
        while active:
            reached = limits.reached()
            if reached is not None:
                reason = reached
                break
            if finish_at is not None and time.perf_counter() >= finish_at:
                finish_at = None
                for member in list(active):
                    if not member.end_early():
                        member.save_resume_point()
                        member.status = STOP_TIME_LIMIT
                        active.remove(member)
                        reason = STOP_TIME_LIMIT
            if time.perf_counter() >= next_save:
                for member in active:
                    member.save_resume_point()
                next_save = time.perf_counter() + checkpoint_interval_s
            for member in list(active):
                if limits.reached() is not None:
                    break
                taken = member.advance(limits.allow(plan.chunk_steps), limits.deadline)
                steps_this_call += taken
                limits.spend(taken)
                bar.update(taken)
                if member.run is not None and member.run.done:
                    member.finish()
                    active.remove(member)
        for member in active:  # only a limit leaves runs unfinished
            member.save_resume_point()
            member.status = reason
    finally:
        bar.close()
        for member in members:
            member.close()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    stopped = any(m.status != STOP_COMPLETE for m in members)
    result = SuiteResult(out, [m.report() for m in members], reason if stopped else STOP_COMPLETE,
                         time.perf_counter() - started, steps_this_call, str(device))
    atomic_write_json(out / STATUS_FILE, result.to_dict())
    return result


class _Member:
    """A run of the suite with its stream and (on the CPU) its own default random state; its training draws come
    from the run's own generator (:func:`~yoeo_policies.trainer.training_generator`), on CUDA too."""

    def __init__(self, spec: SuiteRunSpec, out_dir: Path, config: YOEOConfig | BCConfig) -> None:
        self.spec, self.out_dir, self.config = spec, out_dir, config
        self.run: YOEORun | BCRun | None = None
        self.stream: torch.cuda.Stream | None = None
        self.rng: torch.Tensor | None = None
        self.status = "running"
        self.ended_early = False
        self.finished_state: dict[str, Any] | None = None
        self.spans: dict[str, list[float]] = {}  # stage -> [start of its first turn, end of its last] this call

    @classmethod
    def open(cls, spec: SuiteRunSpec, dataset: EpisodeDataset, config: YOEOConfig | BCConfig, out: Path,
             device: torch.device, spaces_for: SpacesFor | None, resume: bool, overwrite: bool) -> "_Member":
        member = cls(spec, out / spec.name, config)
        state = finished_run_state(member.out_dir) if resume else None
        if state is not None:
            member.status, member.finished_state = STOP_COMPLETE, state
            return member
        observation_space, action_space = spaces_for(dataset, spec.env_id) if spaces_for else (None, None)
        resuming = resume and resume_path(member.out_dir).joinpath("tensors.safetensors").is_file()
        kwargs = dict(config=config, out_dir=member.out_dir, device=device, observation_space=observation_space,
                      action_space=action_space, progress=False, env_id=spec.env_id, resume=resuming,
                      overwrite=overwrite)
        member.run = BCRun(dataset, **kwargs) if spec.algorithm == "bc" else YOEORun(dataset, **kwargs)
        if device.type == "cuda":
            member.stream = torch.cuda.Stream(device)
            member.stream.wait_stream(torch.cuda.current_stream(device))
        else:
            member.rng = torch.get_rng_state()
        return member

    @property
    def total_steps(self) -> int:
        if self.run is None:
            return sum((self.finished_state or {}).get("progress", {}).get("totals", {}).values())
        return sum(self.run.progress_state()["totals"].values())

    @property
    def steps_done(self) -> int:
        if self.run is None:
            return self.total_steps
        return self.run.steps_done

    @contextlib.contextmanager
    def _turn(self) -> Iterator[None]:
        """This run's stream (CUDA) or random stream (CPU) for the duration of its turn."""
        if self.stream is not None:
            with torch.cuda.stream(self.stream):
                yield
            return
        assert self.rng is not None
        outside = torch.get_rng_state()
        torch.set_rng_state(self.rng)
        try:
            yield
        finally:
            self.rng = torch.get_rng_state()
            torch.set_rng_state(outside)

    def advance(self, steps: int, deadline: float | None) -> int:
        assert self.run is not None
        before = self.run.progress_state()["steps"]
        start = time.perf_counter()
        with self._turn():
            self.run.advance(steps, deadline)
        end = time.perf_counter()
        after = self.run.progress_state()["steps"]
        for stage, done in after.items():
            if done != before.get(stage, 0):
                self.spans.setdefault(stage, [start, end])[1] = end
        return sum(after.values()) - sum(before.values())

    def end_early(self) -> bool:
        """End the run's last stage where it stands (see :meth:`StagedRun.end_last_stage_now`)."""
        assert self.run is not None
        self.ended_early = self.run.end_last_stage_now()
        return self.ended_early

    def save_resume_point(self) -> None:
        assert self.run is not None
        with self._turn():
            self.run.save_resume_point()

    def finish(self) -> None:
        assert self.run is not None
        with self._turn():
            self.run.close()
            self.run.finish()
        self.status = STOP_COMPLETE

    def close(self) -> None:
        if self.run is not None:
            self.run.close()

    def report(self) -> SuiteRunStatus:
        spec = self.spec
        if self.run is None:
            state = self.finished_state or {}
            progress = state.get("progress", {})
            steps, totals, seconds = progress.get("steps", {}), progress.get("totals", {}), state.get("timings", {})
        else:
            progress = self.run.progress_state()
            steps, totals, seconds = progress["steps"], progress["totals"], dict(self.run.timings)
        resume_point = None
        if self.status != STOP_COMPLETE:
            resume_point = str(resume_path(self.out_dir))
        return SuiteRunStatus(spec.name, spec.algorithm, spec.dataset, spec.seed, self.status,
                              {k: int(v) for k, v in steps.items()}, {k: int(v) for k, v in totals.items()},
                              {k: float(v) for k, v in seconds.items()}, str(self.out_dir), resume_point,
                              self.ended_early,
                              {f"{stage}_seconds": end - start for stage, (start, end) in self.spans.items()})


def finished_run_state(run_dir: str | Path) -> dict[str, Any] | None:
    """A run directory's resume ``state.json`` when it says the run finished and its checkpoint exists, else
    ``None``."""
    run_dir = Path(run_dir)
    state_file = resume_path(run_dir) / "state.json"
    if not state_file.is_file() or not (run_dir / "checkpoint").is_dir():
        return None
    try:
        state = json.loads(state_file.read_text())
    except (OSError, ValueError):
        return None
    return state if isinstance(state, dict) and state.get("status") == "finished" else None


def _spec_from_dict(data: Any, index: int) -> SuiteRunSpec:
    if not isinstance(data, Mapping):
        raise SuitePlanError(f"suite run #{index} must be an object with name and dataset")
    known = {"name", "dataset", "algorithm", "seed", "config", "env_id"}
    unknown = set(data) - known
    if unknown:
        raise SuitePlanError(f"suite run #{index} ({data.get('name')!r}): unknown field(s) {sorted(unknown)}; "
                             f"known: {sorted(known)}")
    missing = {"name", "dataset"} - set(data)
    if missing:
        raise SuitePlanError(f"suite run #{index}: missing field(s) {sorted(missing)}")
    return SuiteRunSpec(**dict(data))


def expand_runs(datasets: Sequence[str], algorithms: Sequence[str], seeds: Sequence[int],
                config: Mapping[str, Any] | None = None) -> list[SuiteRunSpec]:
    """The cross product as run specs named ``<dataset tail>-<algorithm>-s<seed>`` (e.g. ``hopper-medium-yoeo-s0``
    for ``yoeo-gen/hopper/medium-v0``)."""
    runs = []
    for dataset in datasets:
        tail = _dataset_label(dataset)
        for algorithm in algorithms:
            for seed in seeds:
                runs.append(SuiteRunSpec(f"{tail}-{algorithm}-s{seed}", dataset, algorithm, int(seed),  # type: ignore[arg-type]
                                         dict(config or {})))
    return runs


def _dataset_label(dataset: str) -> str:
    """``yoeo-gen/hopper/medium-v0`` -> ``hopper-medium``; ``pack:/x/hopper-medium-v0`` -> ``hopper-medium``."""
    if dataset.startswith("pack:"):
        text = Path(dataset[len("pack:"):].rstrip("/")).name
    else:
        text = dataset.removeprefix("yoeo-gen/").replace("/", "-")
    text = re.sub(r"-v\d+$", "", Path(text).stem if text.endswith((".hdf5", ".h5")) else text)
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.") or "dataset"


__all__ = ["SuitePlan", "SuitePlanError", "SuiteResult", "SuiteRunSpec", "SuiteRunStatus", "expand_runs",
           "finished_run_state", "train_suite"]
