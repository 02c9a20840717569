"""The YOEO training loop: stage 1 (Y), stage 2 (Q and actor), diagnostics and the checkpoint directory.

A run is an object (:class:`YOEORun`) whose stages are :class:`StageRunner` s that advance in chunks of steps; a
run with an output directory writes a resume point (``OUT/resume/``, see :mod:`yoeo_policies.resume`) every
``checkpoint_interval_s`` seconds and when a time or step limit stops it, and continues from it with
``resume=True`` bit for bit (on the CPU; on CUDA the step graph is captured again after loading).
"""

from __future__ import annotations

import contextlib
import functools
import csv
import io
import json
import math
import random
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Protocol

import numpy as np
import torch
from tqdm.auto import tqdm

from . import diagnostics, gemm_table
from ._io import atomic_write_json, atomic_write_text
from .algorithm import YOEOLearner
from .capture import CapturedStep, StepFn, should_capture
from .config import YOEOConfig
from .data.episodes import Episode, EpisodeDataset
from .data.nstep import NStepSampler
from .resume import (ResumeMismatchError, check_same_run, decode_floats, encode_floats, field_value,
                     history_from_tensors, history_tensors, learner_state, load_learner_state, mark_finished,
                     prepare_out_dir, read_resume_tensors, restore_rng, resume_path, rng_state, write_resume_point)
from .steps import training_step

#: Why a call of :func:`train` / :func:`~yoeo_policies.bc.train_bc` returned.
STOP_COMPLETE = "complete"  # every stage done, final checkpoint written
STOP_TIME_LIMIT = "time_limit"  # time_limit_s reached: resume point written, no final checkpoint
STOP_STEP_LIMIT = "step_limit"  # stop_after_steps reached: resume point written, no final checkpoint
DEFAULT_CHECKPOINT_INTERVAL_S = 120.0

#: Config fields a resumed YOEO run may change (every other field must match the resume point's). A stage's
#: steps may be raised, or lowered to no fewer than the steps it has done; a finished stage's steps stay. The
#: others choose how the steps run, not what they compute: the compiled or eager losses, CUDA graphs or none.
RESUMABLE_OVERRIDES = ("value.steps", "action_value.steps", "snapshot_interval", "compile_autotune",
                       "compile_losses", "capture")

SNAPSHOT_DIR = "snapshots"
#: Snapshots are what a shipped revision is: the policies' networks in half precision.
SNAPSHOT_STORAGE_DTYPE = "float16"


def snapshot_path(out_dir: str | Path, stage: str, step: int) -> Path:
    """``OUT/snapshots/<stage>-<step, 8 digits>``: a run's policy snapshot at ``step`` of its last stage."""
    return Path(out_dir) / SNAPSHOT_DIR / f"{stage}-{step:08d}"


@dataclass
class TrainResult:
    """What :func:`train` produced.

    Attributes:
        learner: the networks (on the training device) as they are when the call returned.
        out_dir: the output directory, or ``None`` when nothing was written.
        diagnostics: the Monte-Carlo diagnostics of the stages finished so far (``stage1``, ``stage2``).
        timings: wall seconds of each stage's updates (over all calls of a resumed run).
        history: the logged metrics per stage (over all calls).
        stop_reason: ``"complete"`` (final checkpoint written), ``"time_limit"`` or ``"step_limit"`` (stopped
            early: a resume point was written and no checkpoint; continue with ``resume=True``).
        steps: steps done in each stage.
        resume_point: the resume point directory of a stopped run, else ``None``.
    """

    learner: YOEOLearner
    out_dir: Path | None
    diagnostics: dict[str, Any]
    timings: dict[str, float]
    history: dict[str, list[dict[str, float]]] = field(default_factory=dict)
    stop_reason: str = STOP_COMPLETE
    steps: dict[str, int] = field(default_factory=dict)
    resume_point: Path | None = None

    @property
    def finished(self) -> bool:
        """Whether every stage ran to its end (and the final checkpoint was written, with an out dir)."""
        return self.stop_reason == STOP_COMPLETE


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``"auto"``/``None`` -> CUDA when available, else CPU."""
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (all devices) from one place."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


TRAINING_DRAWS_STREAM = 1
"""The SeedSequence key that separates a run's training draws from the draws of :func:`seed_everything`."""


def training_generator(seed: int, device: torch.device) -> torch.Generator:
    """The generator of a run's training draws (batch indices, quantile fractions, regulariser actions), on
    ``device``: the run's own, so that runs trained side by side in one process draw independently, each as it
    would alone. Seeded from ``seed`` through NumPy's ``SeedSequence``, so that its numbers are not those of the
    default generator that initialised the networks."""
    words = np.random.SeedSequence([int(seed), TRAINING_DRAWS_STREAM]).generate_state(2, np.uint32)
    generator = torch.Generator(device=device)
    generator.manual_seed((int(words[0]) << 31) ^ int(words[1]))
    return generator


def action_bounds(dataset: EpisodeDataset, action_space: Any | None) -> tuple[np.ndarray, np.ndarray]:
    """The Box the networks' [-1, 1] maps onto: the action space's, else [-1, 1] if the data fit in it."""
    if action_space is not None:
        low = np.asarray(action_space.low, dtype=np.float64)
        high = np.asarray(action_space.high, dtype=np.float64)
    else:
        low, high = -np.ones(dataset.act_dim), np.ones(dataset.act_dim)
    if low.shape != (dataset.act_dim,) or not np.all(np.isfinite(low)) or not np.all(np.isfinite(high)):
        raise ValueError(f"action space must be a finite Box of shape ({dataset.act_dim},), got low {low}")
    actions = np.concatenate([ep.actions for ep in dataset.episodes])
    tol = 1e-6 * np.maximum(1.0, high - low)
    if (actions < low - tol).any() or (actions > high + tol).any():
        raise ValueError(
            "dataset actions fall outside the action bounds "
            f"[{low.min():.3g}, {high.max():.3g}] (data range [{actions.min():.3g}, {actions.max():.3g}]); "
            "pass the environment's action_space"
        )
    return low, high


def normalise_actions(dataset: EpisodeDataset, low: np.ndarray, high: np.ndarray) -> EpisodeDataset:
    """A copy of the dataset with actions mapped affinely from [low, high] to [-1, 1]."""
    if np.allclose(low, -1.0) and np.allclose(high, 1.0):
        return dataset
    mid, half = (high + low) / 2, (high - low) / 2
    episodes = [
        Episode(ep.observations, np.clip((ep.actions - mid) / half, -1, 1), ep.rewards, ep.terminations, ep.truncations)
        for ep in dataset.episodes
    ]
    return EpisodeDataset(episodes, dataset.env_id, dataset.dataset_id, dataset.adapter,
                          dataset.ref_min_score, dataset.ref_max_score, dataset.metadata)


class MetricsLog:
    """Metrics every ``log_interval`` steps, kept in memory and appended to a CSV per stage."""

    def __init__(self, out_dir: Path | None) -> None:
        self.out_dir = out_dir
        self.history: dict[str, list[dict[str, float]]] = {}

    def record(self, stage: str, step: int, metrics: dict[str, torch.Tensor], rate: float) -> dict[str, float]:
        """Append one row (``step``, ``steps_per_second`` and ``metrics`` read back to the host); returns it."""
        row = {"step": float(step), "steps_per_second": rate}
        row.update({key: float(value) for key, value in metrics.items()})
        rows = self.history.setdefault(stage, [])
        rows.append(row)
        if self.out_dir is not None:
            path = self.out_dir / f"{stage}_metrics.csv"
            new = not path.exists() or len(rows) == 1
            with open(path, "w" if new else "a", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=list(row))
                if new:
                    writer.writeheader()
                writer.writerow(row)
        return row

    def restore(self, history: Mapping[str, list[dict[str, float]]]) -> None:
        """Continue from a resume point's ``history``: each stage's CSV is rewritten (atomically) to exactly
        those rows, dropping any row a stopped call appended after its last resume point."""
        self.history = {stage: [dict(row) for row in rows] for stage, rows in history.items()}
        if self.out_dir is None:
            return
        for stage, rows in self.history.items():
            buffer = io.StringIO(newline="")
            writer = csv.DictWriter(buffer, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
            atomic_write_text(self.out_dir / f"{stage}_metrics.csv", buffer.getvalue())


class LoopSettings(Protocol):
    """The fields of a configuration that :class:`StageRunner` reads (``YOEOConfig`` and ``BCConfig`` have them)."""

    capture: str  # "auto", "cuda-graph" or "none"
    log_interval: int  # steps between logged metrics
    tf32: bool  # CUDA float32 matmuls on TF32 tensor cores


@contextlib.contextmanager
def cuda_matmul_tf32(enabled: bool) -> Iterator[None]:
    """CUDA float32 matmuls on TF32 tensor cores (``enabled``) or in full float32 while inside; CPU math and
    the caller's own setting are left as they were."""
    previous = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = enabled
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = previous


def _no_step_left(stage: str) -> StepFn:
    """The step of a stage that has made all its steps (it is never called)."""
    def step() -> dict[str, torch.Tensor]:
        raise RuntimeError(f"{stage} has no steps left")
    return step


class StageRunner:
    """One training stage: ``steps`` updates of ``step_fn``, advanced in chunks by :meth:`advance`.

    The step is CUDA-graph captured where ``config.capture`` says (and more than 8 steps remain) when the first
    chunk starts: the warm-up steps of :class:`~yoeo_policies.capture.CapturedStep` are real steps and count. A
    resumed stage (``steps_done > 0``) captures again. Metrics are logged as stage ``name`` every
    ``config.log_interval`` steps and at the stage's end, the only host reads of the step's outputs. Nothing here
    synchronises the device except logging and the end of the stage (the current stream only), so runners of
    several runs can be advanced in turn on their own CUDA streams. A finished stage lets go of ``step_fn`` (and of
    what it holds, such as stage 2's table of Y levels).

    Args:
        name: the stage (``stage1``, ``stage2``, ``bc``): metrics CSV ``{name}_metrics.csv`` and progress bar.
        step_fn: one update, returning its metrics as device tensors.
        steps: the stage's total steps.
        config: ``capture`` and ``log_interval``.
        device: the training device.
        log: where rows go.
        steps_done: steps already done (a resumed stage).
        seconds: wall seconds already spent on them.
        progress: show a progress bar.
        on_step: called with the stage's step count after every step (on the run's stream).
        generator: the run's generator that ``step_fn`` draws from, registered with the captured graph (CUDA).
    """

    def __init__(self, name: str, step_fn: StepFn, steps: int, config: LoopSettings, device: torch.device,
                 log: MetricsLog, steps_done: int = 0, seconds: float = 0.0, progress: bool = False,
                 on_step: Callable[[int], None] | None = None, generator: torch.Generator | None = None) -> None:
        if not 0 <= steps_done <= steps:
            raise ValueError(f"{name}: steps_done must be between 0 and {steps}, got {steps_done}")
        self.name, self.steps, self.config = name, steps, config
        self.step_fn: StepFn | None = step_fn
        self.device, self.log, self.progress, self.on_step = device, log, progress, on_step
        self.generator = generator
        self.steps_done, self.seconds = steps_done, seconds
        self.capture = should_capture(config.capture, device) and steps - steps_done > 8
        self._step: CapturedStep | None = None
        self._bar: Any = None
        self._mark: tuple[float, int] | None = None  # (time, step) of the last logged row

    @property
    def done(self) -> bool:
        """Whether every step of the stage has run."""
        return self.steps_done >= self.steps

    def advance(self, max_steps: int | None = None, deadline: float | None = None) -> bool:
        """Run up to ``max_steps`` more steps (all that remain when ``None``), stopping early once
        ``time.perf_counter()`` reaches ``deadline``; returns :attr:`done`. The steps (and the graph capture) run
        with CUDA matmuls in TF32 as ``config.tf32`` says.

        At least one step runs (unless ``max_steps`` is 0 or the stage is done), so that a driver always makes
        progress; the first chunk of a captured stage runs at least the capture's warm-up steps (3).
        """
        if self.done:
            self._close_stage()
            return True
        if max_steps is not None and max_steps <= 0:
            return False
        start = time.perf_counter()
        budget = self.steps - self.steps_done if max_steps is None else min(max_steps, self.steps - self.steps_done)
        ran = 0
        with cuda_matmul_tf32(self.config.tf32):
            if self._step is None:
                assert self.step_fn is not None  # released only once the stage is done
                if self.progress:
                    self._bar = tqdm(total=self.steps, initial=self.steps_done, desc=self.name, unit="step",
                                     dynamic_ncols=True, mininterval=1.0)
                self._mark = (start, self.steps_done)
                generators = () if self.generator is None else (self.generator,)
                self._step = CapturedStep(self.step_fn, capture=self.capture, on_warmup=self._after_step,
                                          generators=generators)
                ran = self._step.steps_done
            while ran < budget:
                if deadline is not None and ran and time.perf_counter() >= deadline:
                    break
                self._after_step(self._step())
                ran += 1
        if self.done:
            self._close_stage()
        self.seconds += time.perf_counter() - start
        return self.done

    def _after_step(self, metrics: dict[str, torch.Tensor]) -> None:
        self.steps_done += 1
        done = self.steps_done
        if self.on_step is not None:
            self.on_step(done)
        if done % self.config.log_interval == 0 or done == self.steps:
            now = time.perf_counter()
            last_time, last_step = self._mark or (now, done)
            rate = (done - last_step) / max(now - last_time, 1e-9)
            row = self.log.record(self.name, done, metrics, rate)
            self._mark = (now, done)
            if self._bar is not None:
                self._bar.set_postfix({k.split("/")[-1]: f"{v:.3g}" for k, v in row.items() if k.endswith("loss")})
                self._bar.update(done - self._bar.n)

    def _close_stage(self) -> None:
        if self._step is not None:
            if self.device.type == "cuda":
                torch.cuda.current_stream(self.device).synchronize()
            self._step = None  # frees the graph
        self.step_fn = None
        self.close()

    def close(self) -> None:
        """Close the progress bar (a stopped stage keeps its state and can go on)."""
        if self._bar is not None:
            self._bar.update(self.steps_done - self._bar.n)
            self._bar.close()
            self._bar = None


def run_steps(
    name: str,
    step_fn: Callable[[], dict[str, torch.Tensor]],
    steps: int,
    config: LoopSettings,
    device: torch.device,
    log: MetricsLog,
    progress: bool,
) -> float:
    """Run ``steps`` updates of ``step_fn`` in one go (a :class:`StageRunner` advanced to its end); returns wall
    seconds."""
    runner = StageRunner(name, step_fn, steps, config, device, log, progress=progress)
    runner.advance()
    return runner.seconds


class StagedRun:
    """What :class:`YOEORun` and :class:`~yoeo_policies.bc.BCRun` share: stages run one after the other by
    :class:`StageRunner` s, a resume point, and the checks of a resumed run.

    A subclass sets :attr:`algorithm`, :attr:`stages`, :attr:`step_fields`, :attr:`resumable_overrides`, builds its
    learner, then calls :meth:`_open` (before building) and :meth:`_begin` (after), and implements
    :meth:`_step_fn`, :meth:`_end_stage` and :meth:`finish`. The interface a driver uses is :meth:`advance`,
    :attr:`done`, :attr:`steps_done`, :meth:`save_resume_point`, :meth:`finish` and :meth:`close`.
    """

    algorithm: str = ""
    stages: tuple[str, ...] = ()
    step_fields: Mapping[str, str] = {}  # stage -> dotted config field holding its steps
    resumable_overrides: tuple[str, ...] = ()

    config: Any
    device: torch.device
    out_path: Path | None
    learner: torch.nn.Module
    log: MetricsLog
    progress: bool
    identity: dict[str, Any]
    generator: torch.Generator  # the training draws' (training_generator), set with the learner

    # ---- set-up -----------------------------------------------------------------------------------------

    def _open(self, out_path: Path | None, resume: bool, overwrite: bool) -> dict[str, Any] | None:
        """Check the out dir; the resume point's state when resuming."""
        self.out_path = out_path
        if out_path is None:
            if resume or overwrite:
                raise ValueError("resume and overwrite need an out_dir (the resume point lives there)")
            return None
        return prepare_out_dir(out_path, self.algorithm, resume, overwrite)

    @staticmethod
    def _resolve_config(config: Any, saved: Mapping[str, Any] | None, config_type: Any) -> Any:
        """``config``, else the resume point's (when resuming), else ``config_type()``; validated."""
        if config is None:
            config = config_type.from_dict(saved["config"]) if saved is not None else config_type()
        config.validate()
        return config

    def _check(self, saved: Mapping[str, Any], config_dict: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Refuse another dataset or configuration, or steps below those done; then read (and checksum) the
        resume point's tensors."""
        assert self.out_path is not None
        check_same_run(saved, self.out_path, self.identity, config_dict, self.resumable_overrides)
        progress = saved["progress"]
        current = self.stages.index(progress["stage"])
        for index, stage in enumerate(self.stages):
            name = self.step_fields[stage]
            wanted, done = int(field_value(config_dict, name)), int(progress["steps"].get(stage, 0))
            if index < current and wanted != done:
                raise ResumeMismatchError(name, f"cannot resume {self.out_path}: {stage} finished after {done} steps, "
                                                f"so {name} stays {done} (got {wanted})")
            if index == current and wanted < done:
                raise ResumeMismatchError(name, f"cannot resume {self.out_path}: {stage} has done {done} steps, "
                                                f"{name}={wanted} is fewer")
        return read_resume_tensors(self.out_path, saved)

    def _begin(self, saved: Mapping[str, Any] | None, tensors: Mapping[str, torch.Tensor] | None) -> None:
        """Start at the first stage, or restore the resume point's state (networks, optimisers, metrics,
        timings, extra state, RNG last) and continue its stage."""
        self.steps_by_stage = {stage: 0 for stage in self.stages}
        self.timings: dict[str, float] = {f"{stage}_seconds": 0.0 for stage in self.stages}
        self.stage = self.stages[0]
        if saved is not None and tensors is not None:
            assert self.out_path is not None
            load_learner_state(self.learner, self.optimizers(), saved["learner"], tensors,
                               resume_path(self.out_path))
            self.log.restore(history_from_tensors(saved["history_columns"], tensors))
            self.timings.update({k: float(v) for k, v in saved["timings"].items()})
            self.steps_by_stage.update({k: int(v) for k, v in saved["progress"]["steps"].items()})
            self.stage = saved["progress"]["stage"]
            self._restore_extra(decode_floats(saved.get("extra", {})))
            restore_rng(saved["rng"], tensors, self.device, self.generator)
            if "rng.training" not in tensors:
                warnings.warn(f"the resume point in {self.out_path} predates runs' own training generators: the "
                              "run continues from the same state, with training draws that start again from the "
                              "seed", stacklevel=3)
            if torch.device(saved.get("device", "cpu")).type != self.device.type:
                warnings.warn(f"the run in {self.out_path} moves from {saved.get('device')} to {self.device}: it "
                              "continues from the same state, but not bit for bit (other kernels, and the CUDA "
                              "generator starts from the seed)", stacklevel=3)
        self._start_stage()

    def _start_stage(self) -> None:
        stage = self.stage
        total, done = self._total(stage), self.steps_by_stage[stage]
        # a stage resumed with no steps left needs no step (YOEO's stage-2 step evaluates Y over the dataset)
        step_fn = self._step_fn(stage) if done < total else _no_step_left(stage)
        self.runner: StageRunner | None = StageRunner(
            stage, step_fn, total, self.config, self.device, self.log,
            steps_done=done, seconds=self.timings[f"{stage}_seconds"], progress=self.progress,
            on_step=self._snapshot_hook(stage), generator=self.generator)

    def _snapshot_hook(self, stage: str) -> Callable[[int], None] | None:
        """Every ``config.snapshot_interval`` steps of the last stage (before its last step, which the final
        checkpoint records): a float16 policy snapshot in ``OUT/snapshots/`` (:func:`snapshot_path`)."""
        interval = int(getattr(self.config, "snapshot_interval", 0))
        out_path = self.out_path
        if not interval or out_path is None or stage != self.stages[-1]:
            return None

        def hook(done: int) -> None:
            if done % interval == 0 and done < self._total(stage):
                self._save_snapshot(snapshot_path(out_path, stage, done), done)

        return hook

    def _total(self, stage: str) -> int:
        return int(field_value(self.config.to_dict(), self.step_fields[stage]))

    # ---- subclass hooks ---------------------------------------------------------------------------------

    def optimizers(self) -> Mapping[str, torch.optim.Optimizer]:
        """The learner's optimisers (saved with the resume point)."""
        return self.learner.optimizers  # type: ignore[return-value]

    def _step_fn(self, stage: str) -> StepFn:
        raise NotImplementedError

    def _end_stage(self, stage: str) -> None:
        """Called once when ``stage`` has run all its steps (before the next one starts)."""

    def _save_snapshot(self, path: Path, step: int) -> None:
        """Write the policies as they are at ``step`` of the last stage (float16, what they need only)."""
        raise NotImplementedError

    def _extra_state(self) -> dict[str, Any]:
        """JSON state of the subclass kept in the resume point (NaN allowed)."""
        return {}

    def _restore_extra(self, extra: Mapping[str, Any]) -> None:
        """Inverse of :meth:`_extra_state`."""

    # ---- the loop ---------------------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        """Whether every stage has run all its steps."""
        return self.runner is None

    @property
    def steps_done(self) -> int:
        """Steps done so far over all stages (those of earlier calls included)."""
        if self.runner is not None:
            self.steps_by_stage[self.stage] = self.runner.steps_done
        return sum(self.steps_by_stage.values())

    def advance(self, max_steps: int | None = None, deadline: float | None = None) -> bool:
        """Run up to ``max_steps`` more steps (to the end when ``None``), going from stage to stage, and stop
        early once ``time.perf_counter()`` reaches ``deadline``; returns :attr:`done`.

        At least one step runs (unless ``max_steps`` is 0 or the run is done); a stage's end (its diagnostics) is
        handled as soon as its last step has run, and the next stage starts only before ``deadline``.
        """
        first = True
        while self.runner is not None:
            if max_steps is not None and max_steps <= 0:
                break
            if not first and deadline is not None and time.perf_counter() >= deadline:
                break
            first = False
            runner = self.runner
            before = runner.steps_done
            finished = runner.advance(max_steps, deadline)
            if max_steps is not None:
                max_steps -= runner.steps_done - before
            self.steps_by_stage[self.stage] = runner.steps_done
            self.timings[f"{self.stage}_seconds"] = runner.seconds
            if not finished:
                break
            self._end_stage(self.stage)
            index = self.stages.index(self.stage)
            if index + 1 == len(self.stages):
                self.runner = None
            else:
                self.stage = self.stages[index + 1]
                self._start_stage()
        return self.done

    def end_last_stage_now(self) -> bool:
        """End the last stage at the steps it has done (at least one), which become its configured steps (so the
        checkpoint records what ran); :meth:`advance` then finishes the stage. Returns whether it did: ``False``
        while an earlier stage runs, before the last stage's first step, and once the run is done."""
        runner = self.runner
        if runner is None or self.stage != self.stages[-1] or runner.steps_done < 1:
            return False
        *parents, leaf = self.step_fields[self.stage].split(".")
        holder = self.config
        for part in parents:
            holder = getattr(holder, part)
        setattr(holder, leaf, runner.steps_done)
        runner.steps = runner.steps_done
        self._record_config()
        return True

    def _record_config(self) -> None:
        """Rewrite ``train_config.json``'s configuration block (keyed by the algorithm) with the current config."""
        if self.out_path is None or not (path := self.out_path / "train_config.json").is_file():
            return
        recorded = json.loads(path.read_text(encoding="utf-8"))
        recorded[self.algorithm] = self.config.to_dict()
        atomic_write_json(path, recorded)

    def progress_state(self) -> dict[str, Any]:
        """``{"stage", "steps": {stage: done}, "totals": {stage: steps}}``."""
        self.steps_done  # noqa: B018 (syncs steps_by_stage)
        return {"stage": self.stage, "steps": dict(self.steps_by_stage),
                "totals": {stage: self._total(stage) for stage in self.stages}}

    def _state(self) -> dict[str, Any]:
        return {"algorithm": self.algorithm, "config": self.config.to_dict(), "identity": self.identity,
                "device": str(self.device), "progress": self.progress_state(), "timings": dict(self.timings)}

    def save_resume_point(self) -> Path:
        """Write ``OUT/resume/`` (atomically) with everything needed to continue exactly here; returns it.

        Raises:
            ValueError: the run has no out dir, or has finished (its final checkpoint is what remains).
        """
        if self.out_path is None:
            raise ValueError("a run without out_dir has no resume point")
        if self.done:
            raise ValueError("the run has finished: finish() writes its checkpoint, there is nothing to resume")
        tensors: dict[str, torch.Tensor] = {}
        state = {
            **self._state(),
            "learner": learner_state(self.learner, self.optimizers(), tensors),
            "history_columns": history_tensors(self.log.history, tensors),
            "extra": encode_floats(self._extra_state()),
            "rng": rng_state(self.device, tensors, self.generator),  # last: nothing above draws random numbers
            "saved_at_unix": time.time(),
        }
        return write_resume_point(self.out_path, state, tensors)

    def _mark_finished(self) -> None:
        if self.out_path is not None:
            mark_finished(self.out_path, {**self._state(), "checkpoint": "checkpoint"})

    def close(self) -> None:
        """Close progress bars (the run's state stays as it is)."""
        if self.runner is not None:
            self.runner.close()

    def finish(self) -> Any:
        """Final diagnostics and checkpoint of a done run; its result."""
        raise NotImplementedError

    def stopped(self, reason: str) -> Any:
        """The result of a run stopped early (after its resume point was written)."""
        raise NotImplementedError


class YOEORun(StagedRun):
    """One YOEO training run, advanced in chunks: stage 1 then stage 2, each a :class:`StageRunner`.

    Construction does the set-up of :func:`train` (same arguments) and, with ``resume``, restores the resume
    point; then :meth:`advance` runs steps, :meth:`save_resume_point` writes a resume point, and :meth:`finish`
    writes diagnostics and the checkpoint once :attr:`done`. :func:`train` drives one run with time and step
    limits; several runs can be advanced in turn by a driver of their own.

    Raises:
        FileExistsError: (:class:`~yoeo_policies.resume.ResumePointExistsError`) ``out_dir`` holds an unfinished
            run and neither ``resume`` nor ``overwrite`` was given.
        FileNotFoundError: (:class:`~yoeo_policies.resume.NoResumePointError`) ``resume`` without a resume point.
        ValueError: an invalid configuration; with ``resume``, a different dataset, env id, action space or
            config field (:class:`~yoeo_policies.resume.ResumeMismatchError`, naming it).
        ResumeError: a damaged resume point; :class:`~yoeo_policies.resume.RunFinishedError` when the run has
            finished.
    """

    algorithm = "yoeo"
    stages = ("stage1", "stage2")
    step_fields = {"stage1": "value.steps", "stage2": "action_value.steps"}
    resumable_overrides = RESUMABLE_OVERRIDES

    def __init__(
        self,
        dataset: EpisodeDataset,
        config: YOEOConfig | None = None,
        out_dir: str | Path | None = None,
        device: str | torch.device | None = "auto",
        observation_space: Any | None = None,
        action_space: Any | None = None,
        progress: bool = True,
        env_id: str | None = None,
        *,
        resume: bool = False,
        overwrite: bool = False,
    ) -> None:
        saved = self._open(Path(out_dir) if out_dir is not None else None, resume, overwrite)
        config = self._resolve_config(config, saved, YOEOConfig)
        self.config, self.dataset, self.progress = config, dataset, progress
        self.env_id = env_id or dataset.env_id
        self.observation_space, self.action_space = observation_space, action_space
        self.device = resolve_device(device)
        low, high = action_bounds(dataset, action_space)
        out_path = self.out_path
        compiled_losses = config.compiles_losses_on(self.device)
        # stage 2's batch gathers compiled with the losses, on CUDA: 0.310-0.313 ms per captured H100 step against
        # 0.318-0.321 eager (docs/benchmarks/2026-12-22-s22/)
        self.compiled_gathers = config.compiles_on_cuda(self.device)
        self.identity = {}
        tensors = None
        if out_path is not None:
            self.identity = {"dataset_sha256": self.dataset_record.sha256, "env_id": self.env_id,
                             "action_low": low.tolist(), "action_high": high.tolist()}
            if saved is not None:
                tensors = self._check(saved, config.to_dict())
            out_path.mkdir(parents=True, exist_ok=True)
            atomic_write_json(out_path / "train_config.json", {
                "yoeo": config.to_dict(), "dataset_id": dataset.dataset_id, "env_id": self.env_id,
                "device": str(self.device), "dataset_sha256": self.identity["dataset_sha256"],
                "compiled_losses": compiled_losses, "compiled_gathers": self.compiled_gathers,
                "weight_grad_splits": config.weight_grad_splits_on(self.device),
                "gemm_table": gemm_table.describe_table(
                    gemm_table.table_for_compile(self.device, config.compile_autotune) if compiled_losses else None),
            })
        seed_everything(config.seed)
        device = self.device
        self.generator = training_generator(config.seed, device)
        self.sampler = sampler = NStepSampler(normalise_actions(dataset, low, high), n=config.n_step,
                                              gamma=config.gamma, truncation=config.truncation, device=device)
        self.learner: YOEOLearner = YOEOLearner(dataset.obs_dim, dataset.act_dim, config).to(device)
        self.learner.make_optimizers(capturable=should_capture(config.capture, device))
        if compiled_losses:
            self.learner.compile_losses(autotune=config.compile_autotune,
                                        inductor_options=config.compile_inductor_options)
        self.log = MetricsLog(out_path)
        self.report: dict[str, Any] = {}
        rows, self.report["mc_returns"] = diagnostics.diagnostic_rows(sampler, config.diagnostics_states, config.gamma,
                                                                      seed=config.seed)
        rows_t = torch.as_tensor(rows, device=device)
        self.diag_obs, self.diag_actions = sampler.states[rows_t], sampler.actions[rows_t]
        self.diag_mc = sampler.mc_returns[rows_t].cpu().numpy()
        self._begin(saved, tensors)

    def _step_fn(self, stage: str) -> StepFn:
        # stage 2's step evaluates the frozen Y over the dataset once, here (at the stage's start or on resume)
        with cuda_matmul_tf32(self.config.tf32):
            return training_step(self.learner, self.sampler, self.config.batch_size, stage, self.compiled_gathers,
                                 self.generator)

    @functools.cached_property
    def dataset_record(self) -> Any:
        """The training data's ``DatasetRecord`` (its sha256 hashes every transition: computed once)."""
        from .checkpoint import DatasetRecord

        return DatasetRecord.from_dataset(self.dataset)

    def _checkpoint_metadata(self, snapshot_step: int | None = None) -> Any:
        """The checkpoint metadata of the run (``snapshot_step``: of its snapshot at that stage-2 step)."""
        from .checkpoint import CheckpointMetadata

        config = self.config
        if snapshot_step is None:
            training = {"stage1_steps": config.value.steps, "stage2_steps": config.action_value.steps, **self.timings}
        else:  # (the timings are those of the last chunk, not of the snapshot: left out)
            training = {"stage1_steps": config.value.steps, "stage2_steps": snapshot_step, "snapshot": True}
        return CheckpointMetadata(env_id=self.env_id, observation_space=self.observation_space,
                                  action_space=self.action_space, adapter=dict(self.dataset.adapter),
                                  dataset=self.dataset_record, training=training)

    def _save_snapshot(self, path: Path, step: int) -> None:
        from .checkpoint import SLIM_MODULES, save_checkpoint

        save_checkpoint(path, self.learner, self._checkpoint_metadata(step), modules=SLIM_MODULES,
                        storage_dtype=SNAPSHOT_STORAGE_DTYPE)

    def _end_stage(self, stage: str) -> None:
        if stage == "stage1":
            self.report["stage1"] = diagnostics.value_diagnostics(self.learner.value, self.diag_obs, self.diag_mc)

    def _extra_state(self) -> dict[str, Any]:
        return {"report": self.report}

    def _restore_extra(self, extra: Mapping[str, Any]) -> None:
        self.report = dict(extra.get("report", {}))

    def _result(self, reason: str, resume_point: Path | None) -> TrainResult:
        return TrainResult(self.learner, self.out_path, self.report, dict(self.timings), self.log.history, reason,
                           dict(self.steps_by_stage), resume_point)

    def stopped(self, reason: str) -> TrainResult:
        """The result of a run stopped early (``reason``: ``"time_limit"`` or ``"step_limit"``)."""
        self.steps_done  # noqa: B018 (syncs steps_by_stage)
        return self._result(reason, resume_path(self.out_path) if self.out_path is not None else None)

    def finish(self) -> TrainResult:
        """Stage-2 diagnostics, ``diagnostics.json``/``.png`` and ``checkpoint/`` of a done run; marks its
        resume point finished."""
        if not self.done:
            raise RuntimeError(f"the run is not done ({self.stage} at step {self.steps_done}); advance it first")
        stage2, arrays = diagnostics.action_value_diagnostics(self.learner.q, self.learner.value, self.diag_obs,
                                                              self.diag_actions, self.diag_mc)
        stage2["actor"] = diagnostics.actor_diagnostics(self.learner.actor, self.learner.q, self.diag_obs,
                                                        self.diag_actions)
        self.report["stage2"] = stage2
        out_path = self.out_path
        if out_path is not None:
            expectation = diagnostics.value_expectation(self.learner.value, self.diag_obs).mean(0).cpu().numpy()
            diagnostics.plot_value_diagnostics(
                out_path / "diagnostics.png", self.diag_mc, expectation, arrays["q_data"], arrays["q_uniform"],
                title=f"YOEO diagnostics: {self.dataset.dataset_id}")
            atomic_write_json(out_path / "diagnostics.json", _finite(self.report))
            from .checkpoint import save_checkpoint

            save_checkpoint(out_path / "checkpoint", self.learner, self._checkpoint_metadata())
            self._mark_finished()
        return self._result(STOP_COMPLETE, None)


class ResumableRun(Protocol):
    """What :func:`drive_run` needs of a run (:class:`YOEORun`, :class:`~yoeo_policies.bc.BCRun`)."""

    out_path: Path | None

    @property
    def done(self) -> bool: ...

    @property
    def steps_done(self) -> int: ...

    def advance(self, max_steps: int | None = None, deadline: float | None = None) -> bool: ...

    def save_resume_point(self) -> Path: ...


def check_limits(out_dir: Any, time_limit_s: float | None, checkpoint_interval_s: float,
                 stop_after_steps: int | None) -> None:
    """Validate the limits of :func:`train` / :func:`~yoeo_policies.bc.train_bc` (``ValueError``)."""
    if time_limit_s is not None and not time_limit_s >= 0:
        raise ValueError(f"time_limit_s must be >= 0 seconds, got {time_limit_s}")
    if not checkpoint_interval_s > 0:
        raise ValueError(f"checkpoint_interval_s must be > 0 seconds (math.inf: never), got {checkpoint_interval_s}")
    if stop_after_steps is not None and stop_after_steps < 0:
        raise ValueError(f"stop_after_steps must be >= 0, got {stop_after_steps}")
    if out_dir is None and (time_limit_s is not None or stop_after_steps is not None):
        raise ValueError("time_limit_s and stop_after_steps need an out_dir: a stopped run continues from the "
                         "resume point written there")


class CallLimits:
    """The limits of one call: a wall-clock deadline and a step budget, either of which may be absent.

    Args:
        time_limit_s: seconds after ``started`` at which the call stops (``None``: no deadline).
        stop_after_steps: steps the call may run (``None``: no budget).
        started: a ``time.perf_counter()`` value (default now).
    """

    def __init__(self, time_limit_s: float | None, stop_after_steps: int | None,
                 started: float | None = None) -> None:
        started = time.perf_counter() if started is None else started
        self.deadline = None if time_limit_s is None else started + time_limit_s
        self.budget = stop_after_steps

    def reached(self) -> str | None:
        """``"time_limit"`` or ``"step_limit"`` once a limit is reached, else ``None``."""
        if self.deadline is not None and time.perf_counter() >= self.deadline:
            return STOP_TIME_LIMIT
        if self.budget is not None and self.budget <= 0:
            return STOP_STEP_LIMIT
        return None

    def allow(self, steps: int | None) -> int | None:
        """How many of ``steps`` (``None``: unbounded) the budget still allows."""
        if self.budget is None:
            return steps
        return self.budget if steps is None else min(steps, self.budget)

    def spend(self, steps: int) -> None:
        """Count ``steps`` against the budget."""
        if self.budget is not None:
            self.budget -= steps


def drive_run(run: ResumableRun, *, time_limit_s: float | None = None,
              checkpoint_interval_s: float = DEFAULT_CHECKPOINT_INTERVAL_S, stop_after_steps: int | None = None,
              started: float | None = None) -> str:
    """Advance ``run`` until it is done (``"complete"``), ``time_limit_s`` seconds after ``started`` (a
    ``time.perf_counter()`` value, default now) have passed (``"time_limit"``) or ``stop_after_steps`` steps of
    this call have run (``"step_limit"``). A run with an out dir writes a resume point every
    ``checkpoint_interval_s`` seconds and when a limit stops it. Returns the reason."""
    limits = CallLimits(time_limit_s, stop_after_steps, started)
    saving = run.out_path is not None
    next_save = time.perf_counter() + checkpoint_interval_s if saving else math.inf
    reason = STOP_COMPLETE
    while not run.done:
        reached = limits.reached()
        if reached is not None:
            reason = reached
            break
        if time.perf_counter() >= next_save:
            run.save_resume_point()
            next_save = time.perf_counter() + checkpoint_interval_s
        # advance() runs at least one step, so that the loop makes progress however short the interval
        stop_at = min(math.inf if limits.deadline is None else limits.deadline, next_save)
        before = run.steps_done
        run.advance(limits.allow(None), None if math.isinf(stop_at) else stop_at)
        limits.spend(run.steps_done - before)
    if reason != STOP_COMPLETE and saving:
        run.save_resume_point()
    return reason


def run_within_limits(open_run: Callable[[], StagedRun], out_dir: Any, *, time_limit_s: float | None,
                      checkpoint_interval_s: float, stop_after_steps: int | None) -> Any:
    """Check the limits, open the run (set-up counts against ``time_limit_s``), drive it with :func:`drive_run`
    and return its :meth:`~StagedRun.finish` result, or its :meth:`~StagedRun.stopped` result at a limit."""
    started = time.perf_counter()
    check_limits(out_dir, time_limit_s, checkpoint_interval_s, stop_after_steps)
    run = open_run()
    try:
        reason = drive_run(run, time_limit_s=time_limit_s, checkpoint_interval_s=checkpoint_interval_s,
                           stop_after_steps=stop_after_steps, started=started)
    finally:
        run.close()
    return run.finish() if reason == STOP_COMPLETE else run.stopped(reason)


def train(
    dataset: EpisodeDataset,
    config: YOEOConfig | None = None,
    out_dir: str | Path | None = None,
    device: str | torch.device | None = "auto",
    observation_space: Any | None = None,
    action_space: Any | None = None,
    progress: bool = True,
    env_id: str | None = None,
    *,
    time_limit_s: float | None = None,
    resume: bool = False,
    checkpoint_interval_s: float = DEFAULT_CHECKPOINT_INTERVAL_S,
    overwrite: bool = False,
    stop_after_steps: int | None = None,
) -> TrainResult:
    """Train YOEO on an offline dataset; with an ``out_dir``, resumably.

    Args:
        dataset: the episodes (see :mod:`yoeo_policies.data`).
        config: hyperparameters; the paper's defaults when ``None`` (with ``resume``: the run's own). A resumed
            run may change only :data:`RESUMABLE_OVERRIDES`.
        out_dir: where to write ``train_config.json``, metric CSVs, the resume point ``resume/``, and at the end
            ``diagnostics.json``/``.png`` and ``checkpoint/``; nothing is written when ``None``.
        device: ``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"``, ...
        observation_space / action_space: the environment's spaces (recorded in the checkpoint; the action
            space's bounds define the normalised action box).
        progress: show progress bars.
        env_id: the Gymnasium env id the policies are for (default: the dataset's).
        time_limit_s: stop after this many wall seconds of this call (set-up included), write a resume point and
            return a result with ``stop_reason="time_limit"`` (no checkpoint). Leave a margin for the final
            diagnostics and checkpoint when the run may finish in this call.
        resume: continue the run in ``out_dir`` from its resume point (refused when the dataset's sha256, the env
            id, the action bounds or a config field other than :data:`RESUMABLE_OVERRIDES` differ).
        checkpoint_interval_s: wall seconds between resume points (``math.inf``: only at a stop).
        overwrite: discard an unfinished run's resume point in ``out_dir`` and start again (without it, that is
            refused).
        stop_after_steps: stop, as the time limit does, after this many steps of this call (both stages counted);
            ``stop_reason="step_limit"``. For tests and step-budgeted calls.

    Raises:
        see :class:`YOEORun`.
    """
    return run_within_limits(
        lambda: YOEORun(dataset, config, out_dir, device, observation_space, action_space, progress, env_id,
                        resume=resume, overwrite=overwrite),
        out_dir, time_limit_s=time_limit_s, checkpoint_interval_s=checkpoint_interval_s,
        stop_after_steps=stop_after_steps)


def _finite(obj: Any) -> Any:
    """Replace NaN/inf by None so that the report is strict JSON."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj
