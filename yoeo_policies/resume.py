"""Resume points of the offline training runs (YOEO's two stages and behaviour cloning).

A run with an output directory keeps its exact state in ``OUT/resume/``, written atomically (the directory is
built aside and renamed into place, see :func:`yoeo_policies._io.replace_directory`), with no pickle::

    resume/state.json             format, status ("running" or "finished"), the run's identity (algorithm, config,
                                  dataset sha256, env id, action bounds), progress (stage, steps done per stage),
                                  timings, stage diagnostics, metric columns, RNG states (Python, NumPy) and the JSON
                                  skeleton of the tensors with the sha256 and size of tensors.safetensors
    resume/tensors.safetensors    learner parameters and buffers (target networks included), optimiser states,
                                  the metric history, the torch CPU and CUDA generator states, NumPy's key

A finished run replaces its resume point by a small ``state.json`` with ``"status": "finished"`` (no tensors):
resuming it says so, and a new run in the same directory may start over. An unfinished resume point is never
overwritten silently: a new run there needs ``overwrite``.

The helpers here are shared by :class:`yoeo_policies.trainer.YOEORun` and :class:`yoeo_policies.bc.BCRun`; the
tensor layout follows the online SAC trainer's checkpoints (:mod:`yoeo_policies.online.state_io`).
"""

from __future__ import annotations

import json
import math
import random
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
import torch

from ._io import atomic_write_json, replace_directory
from .config import flatten_config

if TYPE_CHECKING:
    from types import ModuleType

RESUME_DIR = "resume"
STATE_FILE = "state.json"
TENSORS_FILE = "tensors.safetensors"
RESUME_FORMAT = "yoeo-train-resume"
FORMAT_VERSION = 1
RUNNING = "running"
FINISHED = "finished"

_FLOAT = "__float__"


def _state_io() -> "ModuleType":
    # imported on use: yoeo_policies.online imports yoeo_policies.trainer, which imports this module
    from .online import state_io

    return state_io


class ResumeError(RuntimeError):
    """A resume point is missing, damaged, of another run, or cannot be continued."""


class ResumeMismatchError(ResumeError, ValueError):
    """The run asked for differs from the one the resume point holds; ``field`` names the first difference."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


class RunFinishedError(ResumeError):
    """The resume point belongs to a run that has finished: there is nothing to resume."""


class NoResumePointError(ResumeError, FileNotFoundError):
    """``resume`` was asked for where no resume point exists."""


class ResumePointExistsError(ResumeError, FileExistsError):
    """A new run was asked for where an unfinished run's resume point exists."""


def resume_path(out_dir: str | Path) -> Path:
    """``out_dir/resume``."""
    return Path(out_dir) / RESUME_DIR


def read_state(out_dir: str | Path) -> dict[str, Any]:
    """The resume point's ``state.json`` (format checked).

    Raises:
        NoResumePointError: there is none.
        ResumeError: unreadable JSON or another format.
    """
    path = resume_path(out_dir) / STATE_FILE
    if not path.is_file():
        raise NoResumePointError(f"cannot resume: {path} does not exist (no resume point in {out_dir}); start the "
                                 "run without resume")
    state_io = _state_io()
    try:
        state = state_io.read_json(path, "resume point")
    except state_io.RunStateError as error:
        raise ResumeError(f"{error}: the resume point is damaged; start again with overwrite") from error
    fmt = state.get("format") if isinstance(state, dict) else None
    if not isinstance(fmt, dict) or fmt.get("name") != RESUME_FORMAT or fmt.get("version") != FORMAT_VERSION:
        raise ResumeError(f"{path} is not a {RESUME_FORMAT} v{FORMAT_VERSION} resume point (format {fmt!r})")
    return state


def resume_status(out_dir: str | Path) -> str | None:
    """``None`` (no resume point), ``"running"`` or ``"finished"``; a damaged one counts as running."""
    if not (resume_path(out_dir) / STATE_FILE).is_file():
        return None
    try:
        return FINISHED if read_state(out_dir).get("status") == FINISHED else RUNNING
    except ResumeError:
        return RUNNING


def describe_progress(state: Mapping[str, Any]) -> str:
    """``"stage2 at step 300 of 1000"`` from a state's progress entry."""
    progress = state.get("progress", {})
    stage = progress.get("stage", "?")
    done, total = progress.get("steps", {}).get(stage, "?"), progress.get("totals", {}).get(stage, "?")
    return f"{stage} at step {done} of {total}"


def prepare_out_dir(out_dir: str | Path, algorithm: str, resume: bool, overwrite: bool) -> dict[str, Any] | None:
    """Check what ``out_dir`` holds against ``resume``/``overwrite``; the resume state when resuming.

    Without ``resume`` a finished run's marker (and, with ``overwrite``, an unfinished resume point) is removed so
    that the new run starts clean.

    Raises:
        ValueError: ``resume`` and ``overwrite`` together.
        NoResumePointError: ``resume`` without a resume point.
        RunFinishedError: ``resume`` of a finished run.
        ResumeMismatchError: ``resume`` of another algorithm's run (field ``algorithm``).
        ResumePointExistsError: a new run over an unfinished one without ``overwrite``.
    """
    out = Path(out_dir)
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other: resume continues the run in out_dir, overwrite "
                         "starts a new one there")
    if resume:
        state = read_state(out)
        other = state.get("algorithm")
        if other != algorithm:
            raise ResumeMismatchError("algorithm", f"cannot resume {out}: it holds a {other!r} run, not "
                                                   f"{algorithm!r} (yoeo train --algorithm {other})")
        if state.get("status") == FINISHED:
            steps = ", ".join(f"{k} {v} steps" for k, v in state.get("progress", {}).get("steps", {}).items())
            raise RunFinishedError(f"the {algorithm} run in {out} has finished ({steps}); its checkpoint is "
                                   f"{out / state.get('checkpoint', 'checkpoint')}: nothing to resume (start a new run "
                                   "with overwrite, or in another directory)")
        return state
    status = resume_status(out)
    if status == RUNNING and not overwrite:
        try:
            where = f" ({describe_progress(read_state(out))})"
        except ResumeError:
            where = ""
        raise ResumePointExistsError(
            f"{out} holds the resume point of an unfinished run{where}; pass resume=True (yoeo train ... --resume) "
            "to continue it, overwrite=True (--overwrite) to discard it and start again, or choose another directory")
    if status is not None:
        shutil.rmtree(resume_path(out))
    return None


# ---- writing and reading --------------------------------------------------------------------------------------


def write_resume_point(out_dir: str | Path, state: Mapping[str, Any], tensors: Mapping[str, torch.Tensor]) -> Path:
    """Write ``resume/`` atomically: ``tensors.safetensors`` and ``state.json`` (``state`` plus format and the
    tensors file's sha256 and size). Returns the directory."""

    def fill(staging: Path) -> None:
        files = {TENSORS_FILE: _state_io().write_tensors(staging / TENSORS_FILE, tensors)}
        atomic_write_json(staging / STATE_FILE, {"format": {"name": RESUME_FORMAT, "version": FORMAT_VERSION},
                                                 **state, "status": RUNNING, "files": files})

    return replace_directory(resume_path(out_dir), fill)


def mark_finished(out_dir: str | Path, state: Mapping[str, Any]) -> Path:
    """Replace the resume point by the finished marker (``state.json`` with ``"status": "finished"``, no
    tensors). Returns the directory."""

    def fill(staging: Path) -> None:
        atomic_write_json(staging / STATE_FILE, {"format": {"name": RESUME_FORMAT, "version": FORMAT_VERSION},
                                                 **state, "status": FINISHED, "files": {}})

    return replace_directory(resume_path(out_dir), fill)


def read_resume_tensors(out_dir: str | Path, state: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """The tensors of the resume point, after checking their file's size and sha256 against ``state.json``.

    Raises:
        ResumeError: a missing, truncated or altered tensors file.
    """
    path = resume_path(out_dir) / TENSORS_FILE
    entry = state.get("files", {}).get(TENSORS_FILE)
    if not isinstance(entry, Mapping) or "sha256" not in entry:
        raise ResumeError(f"{resume_path(out_dir) / STATE_FILE} records no checksum for {TENSORS_FILE}")
    state_io = _state_io()
    try:
        return state_io.read_tensors(path, entry)
    except state_io.RunStateError as error:
        raise ResumeError(f"the resume point of {out_dir} is damaged: {error}; start again with overwrite") from error


# ---- the run's identity ---------------------------------------------------------------------------------------


def config_differences(saved: Mapping[str, Any], requested: Mapping[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(dotted field, saved value, requested value)`` of every field that differs (JSON-normalised, so tuples
    and lists compare equal); missing fields compare as ``None``."""
    a = flatten_config(json.loads(json.dumps(dict(saved))))
    b = flatten_config(json.loads(json.dumps(dict(requested))))
    return [(key, a.get(key), b.get(key)) for key in sorted(set(a) | set(b), key=lambda k: (k.count("."), k))
            if a.get(key) != b.get(key)]


def field_value(config: Mapping[str, Any], dotted: str) -> Any:
    """``config["value"]["steps"]`` for ``"value.steps"``."""
    value: Any = config
    for part in dotted.split("."):
        value = value[part]
    return value


def check_same_run(state: Mapping[str, Any], out_dir: str | Path, identity: Mapping[str, Any],
                   config: Mapping[str, Any], overrides: Sequence[str]) -> None:
    """Refuse to resume a run with other data or settings than the resume point's.

    Args:
        state: the resume point's ``state.json``.
        out_dir: the run directory (for messages).
        identity: ``dataset_sha256``, ``env_id``, ``action_low``, ``action_high`` of the run asked for.
        config: the requested configuration (``to_dict()``).
        overrides: the dotted config fields a resumed run may change.

    Raises:
        ResumeMismatchError: naming the first field that differs.
    """
    saved_identity = state.get("identity", {})
    for key, value in identity.items():
        have = json.loads(json.dumps(saved_identity.get(key)))
        if have != json.loads(json.dumps(value)):
            what = "the dataset" if key == "dataset_sha256" else key
            raise ResumeMismatchError(key, f"cannot resume {out_dir}: {what} differs from the run's ({key} is "
                                           f"{value!r}, the run started with {have!r})")
    for key, had, got in config_differences(state.get("config", {}), config):
        if key not in overrides:
            raise ResumeMismatchError(key, f"cannot resume {out_dir}: config field {key!r} is {got!r}, the run "
                                           f"started with {had!r}; a resumed run keeps its configuration (only "
                                           f"{', '.join(overrides)} may change)")


# ---- learner, metrics, diagnostics and RNG ----------------------------------------------------------------


def learner_state(module: torch.nn.Module, optimizers: Mapping[str, torch.optim.Optimizer],
                  tensors: dict[str, torch.Tensor]) -> dict[str, Any]:
    """JSON skeleton of the module's ``state_dict`` and the optimisers' states; their tensors go to ``tensors``."""
    state_io = _state_io()
    return {"module": state_io.flatten(module.state_dict(), "module", tensors),
            "optimizers": {name: state_io.flatten(state_io.optimizer_state(opt), f"optimizer.{name}", tensors)
                           for name, opt in optimizers.items()}}


def load_learner_state(module: torch.nn.Module, optimizers: Mapping[str, torch.optim.Optimizer],
                       skeleton: Mapping[str, Any], tensors: Mapping[str, torch.Tensor], where: Path) -> None:
    """Inverse of :func:`learner_state` (in place; parameters keep their storage, so graphs captured later see
    them)."""
    state_io = _state_io()
    try:
        module.load_state_dict(state_io.unflatten(skeleton["module"], tensors))
        if set(skeleton["optimizers"]) != set(optimizers):
            raise KeyError(f"optimisers {sorted(skeleton['optimizers'])}, expected {sorted(optimizers)}")
        for name, optimizer in optimizers.items():
            state_io.load_optimizer_state(optimizer, state_io.unflatten(skeleton["optimizers"][name], tensors,
                                                                        int_keys=True))
    except (state_io.RunStateError, RuntimeError, KeyError, ValueError, TypeError) as error:
        raise ResumeError(f"the resume point {where} does not fit the configured networks: {error}") from error


def history_tensors(history: Mapping[str, list[dict[str, float]]],
                    tensors: dict[str, torch.Tensor]) -> dict[str, list[str]]:
    """Put each stage's metric rows into ``tensors`` as a float64 ``(rows, columns)`` matrix (exact, NaN kept);
    returns the column names per stage."""
    columns: dict[str, list[str]] = {}
    for stage, rows in history.items():
        if not rows:
            continue
        names = list(rows[0])
        if any(list(row) != names for row in rows):
            raise ValueError(f"the {stage} metric rows do not all have the same columns")
        tensors[f"history.{stage}"] = torch.tensor([[row[c] for c in names] for row in rows], dtype=torch.float64)
        columns[stage] = names
    return columns


def history_from_tensors(columns: Mapping[str, list[str]],
                         tensors: Mapping[str, torch.Tensor]) -> dict[str, list[dict[str, float]]]:
    """Inverse of :func:`history_tensors`."""
    history: dict[str, list[dict[str, float]]] = {}
    for stage, names in columns.items():
        key = f"history.{stage}"
        if key not in tensors:
            raise ResumeError(f"tensor {key!r} is missing from the resume point")
        history[stage] = [dict(zip(names, row)) for row in tensors[key].tolist()]
    return history


def encode_floats(obj: Any) -> Any:
    """JSON-safe copy of ``obj`` with NaN and infinities kept as ``{"__float__": "nan"}`` (see
    :func:`decode_floats`)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return {_FLOAT: repr(obj)}
    if isinstance(obj, Mapping):
        return {str(k): encode_floats(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [encode_floats(v) for v in obj]
    return obj


def decode_floats(obj: Any) -> Any:
    """Inverse of :func:`encode_floats`."""
    if isinstance(obj, dict):
        if set(obj) == {_FLOAT}:
            return float(obj[_FLOAT])
        return {k: decode_floats(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode_floats(v) for v in obj]
    return obj


def rng_state(device: torch.device, tensors: dict[str, torch.Tensor],
              generator: torch.Generator | None = None) -> dict[str, Any]:
    """The Python, NumPy (legacy global), torch CPU and (on CUDA) the device's generator states, and the run's
    own training ``generator`` 's; tensors go to ``tensors``, the rest is returned as JSON."""
    version, internal, gauss = random.getstate()
    name, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)  # type: ignore[misc]
    tensors["rng.torch_cpu"] = torch.get_rng_state()
    tensors["rng.numpy_keys"] = torch.from_numpy(np.asarray(keys, dtype=np.int64))
    if device.type == "cuda":
        tensors["rng.torch_cuda"] = torch.cuda.get_rng_state(device)
    state = {"python": {"version": version, "state": list(internal), "gauss_next": gauss},
             "numpy": {"name": name, "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
             "cuda": device.type == "cuda"}
    if generator is not None:
        tensors["rng.training"] = generator.get_state()
        state["training_device"] = generator.device.type
    return state


def restore_rng(saved: Mapping[str, Any], tensors: Mapping[str, torch.Tensor], device: torch.device,
                generator: torch.Generator | None = None) -> bool:
    """Restore what :func:`rng_state` saved; returns whether the device's generators were restored too
    (``False`` when the run moved between the CPU and CUDA, or when the resume point predates runs' own
    training generators and ``generator`` keeps its seeded start)."""
    py = saved["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss_next"]))
    np_meta = saved["numpy"]
    keys = tensors["rng.numpy_keys"].numpy().astype(np.uint32)
    np.random.set_state((np_meta["name"], keys, np_meta["pos"], np_meta["has_gauss"], np_meta["cached_gaussian"]))
    torch.set_rng_state(tensors["rng.torch_cpu"])
    restored_training = True
    if generator is not None:
        restored_training = ("rng.training" in tensors and saved.get("training_device") == generator.device.type)
        if restored_training:
            generator.set_state(tensors["rng.training"])
    if device.type == "cuda" and "rng.torch_cuda" in tensors:
        torch.cuda.set_rng_state(tensors["rng.torch_cuda"], device)
        return restored_training
    return device.type != "cuda" and "rng.torch_cuda" not in tensors and restored_training


__all__ = [
    "FINISHED", "RESUME_DIR", "RUNNING", "NoResumePointError", "ResumeError", "ResumeMismatchError",
    "ResumePointExistsError", "RunFinishedError", "check_same_run", "config_differences", "decode_floats",
    "describe_progress", "encode_floats", "field_value", "history_from_tensors", "history_tensors",
    "learner_state", "load_learner_state", "mark_finished", "prepare_out_dir", "read_resume_tensors", "read_state",
    "restore_rng", "resume_path", "resume_status", "rng_state", "write_resume_point",
]
