"""The checkpoint directory: ``config.json`` + ``model.safetensors`` (+ ``optimizer.safetensors``), no pickle.

``config.json`` holds the format name and version, the algorithm (``"yoeo"``, or ``"bc"`` for the behaviour-cloning
baseline of :mod:`yoeo_policies.bc`; checkpoints without the entry are YOEO's) and its configuration
(``yoeo_config`` or ``bc_config``), the environment id, the observation and action spaces (see
:mod:`yoeo_policies.spaces`), the observation adapter, the dataset the model was trained on (id, sha256, size,
where to find it), the network dimensions, package versions, training progress and the sha256 and size of every
tensor file. A YOEO ``model.safetensors`` holds the state dicts of ``value``, ``value_target``, ``q`` and ``actor``
under those prefixes. ``optimizer.safetensors`` (optional, for resuming) holds the optimiser tensors; the
optimisers' hyperparameters are in ``config.json``.

A YOEO ``config.json`` lists the networks its ``model.safetensors`` holds under ``"modules"`` (checkpoints without
the entry hold all four). A *slim* checkpoint (:func:`slim_checkpoint`, ``yoeo publish --slim``) holds only what
the published policies need, ``q`` and ``actor`` (:data:`SLIM_MODULES`), or one of them, and no optimiser state;
its ``"full_checkpoint"`` entry records where the full checkpoint was and the checksums of its files. Loading it
gives a learner whose left-out networks are :class:`AbsentModule` placeholders: the actor policy, the
non-parametric policy and the critic's Q values work, while the critic's value quantiles, resuming training or any
other use of the value ensemble raise :class:`MissingModuleError`, which names the full checkpoint.

:func:`save_checkpoint` / :func:`load_checkpoint` read and write YOEO learners; :func:`write_checkpoint`,
:func:`read_config`, :func:`read_tensors` and :func:`load_module_state` are the algorithm-independent parts that
:mod:`yoeo_policies.bc` builds on; :func:`slim_checkpoint` and :func:`checkpoint_contents` work on both. A loader
given another algorithm's checkpoint raises :class:`AlgorithmMismatchError`.

A checkpoint is written into a temporary sibling directory and renamed into place, so a reader sees the old
checkpoint or the whole new one. Loading verifies the format, every checksum and every tensor shape and raises
:class:`CheckpointError` with the reason.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence

import gymnasium as gym
import torch
from safetensors.torch import load as safetensors_load
from safetensors.torch import save as safetensors_save

from ._io import atomic_write_json, replace_directory, sha256_file
from ._version import package_version
from .algorithm import YOEOLearner
from .config import YOEOConfig
from .spaces import space_from_json, space_to_json

FORMAT_NAME = "yoeo-policies-checkpoint"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
OPTIMIZER_FILE = "optimizer.safetensors"
MODULES = ("value", "value_target", "q", "actor")
#: The networks a slim checkpoint keeps by default: what the actor policy (``actor``) and the non-parametric
#: policy and the critic's Q values (``q``) need. ``value`` and ``value_target`` serve training, resuming and the
#: critic's value quantiles only.
SLIM_MODULES = ("q", "actor")
#: What each YOEO network is, and what needs it (for error messages and model cards).
MODULE_ROLES: dict[str, str] = {
    "value": "the value ensemble Y (stage-1 training, stage-2 targets, Critic.value_quantiles)",
    "value_target": "the value ensemble's EMA target (stage-1 training)",
    "q": "the Q ensemble (NonParametricPolicy, Critic.q_values / min_q, stage-2 training)",
    "actor": "the actor (ActorPolicy, stage-2 training)",
}
_MODULE_NAMES = {"value": "the value ensemble", "value_target": "the value ensemble's target",
                 "q": "the Q ensemble", "actor": "the actor"}
#: Algorithm -> the config.json entry holding its configuration.
ALGORITHMS: dict[str, str] = {"yoeo": "yoeo_config", "bc": "bc_config"}
_ALGORITHM_NAMES = {"yoeo": "YOEO", "bc": "behaviour-cloning (BC)"}
_CONTENTS = {
    "yoeo": "",
    "bc": ": it holds one BC policy network, none of YOEO's value, Q and actor networks",
}
_HOW_TO_LOAD = {
    "yoeo": "load it with ActorPolicy.from_pretrained(path) (or NonParametricPolicy's or Critic's), or "
            "load_policy(path, kind='actor' | 'nonparametric' | 'critic')",
    "bc": "load it with yoeo_policies.policies.BCPolicy.from_pretrained(path) or load_policy(path) "
          "(kind 'auto' or 'bc')",
}
_SAFETENSORS_METADATA = {"format": "pt", "producer": FORMAT_NAME}
#: How a checkpoint may store its network tensors (``config.json`` ``"storage_dtype"``; absent: float32). A float16
#: slim copy (:func:`slim_checkpoint`) is half the size; loading casts the tensors back to float32.
STORAGE_DTYPES: dict[str, torch.dtype] = {"float32": torch.float32, "float16": torch.float16}


class CheckpointError(RuntimeError):
    """A checkpoint directory is missing, incomplete, corrupted, of another format version or of other shapes."""


class AlgorithmMismatchError(CheckpointError):
    """A checkpoint of another algorithm than the loader reads (a BC checkpoint has no YOEO networks, and a YOEO
    checkpoint is no BC policy).

    Attributes:
        found: the checkpoint's algorithm.
        expected: the algorithm the loader reads.
    """

    def __init__(self, directory: Path, found: str, expected: str) -> None:
        super().__init__(
            f"{directory} is a {_ALGORITHM_NAMES[found]} checkpoint, not a {_ALGORITHM_NAMES[expected]} one"
            f"{_CONTENTS[found]}; {_HOW_TO_LOAD[found]}"
        )
        self.found, self.expected = found, expected


def _describe_full_checkpoint(full: Mapping[str, Any] | None) -> str:
    """Where the full checkpoint of a slim one is, for messages."""
    if not isinstance(full, Mapping) or not full.get("path"):
        return ("no full checkpoint is recorded: use the training run's checkpoint/ directory "
                "(yoeo train --out DIR writes DIR/checkpoint)")
    model = (full.get("files") or {}).get(MODEL_FILE) or {}
    digest = f" (its {MODEL_FILE} has sha256 {model['sha256']})" if model.get("sha256") else ""
    return f"the full checkpoint was published from {full['path']}{digest}: load that one"


class MissingModuleError(CheckpointError, AttributeError):
    """A network that a slim checkpoint was published without was asked for (the value quantiles, resuming
    training, or a policy whose network was left out).

    It is also an ``AttributeError``, so ``hasattr`` on a left-out network is ``False``.

    Attributes:
        directory: the slim checkpoint.
        module: the missing network (``"value"``, ``"value_target"``, ``"q"`` or ``"actor"``).
        modules: the networks the checkpoint holds.
        full_checkpoint: its ``"full_checkpoint"`` record (path and file checksums), or ``None``.
    """

    def __init__(self, directory: str | os.PathLike[str] | None, module: str, modules: Sequence[str],
                 full_checkpoint: Mapping[str, Any] | None, needed_for: str) -> None:
        where = f"{directory}" if directory is not None else "this learner"
        held = ", ".join(modules) or "no network"
        super().__init__(
            f"{needed_for} needs {_MODULE_NAMES.get(module, module)} ({module!r}), but {where} is a slim "
            f"checkpoint published without {_MODULE_NAMES.get(module, module)}: it holds {held} only; "
            f"{_describe_full_checkpoint(full_checkpoint)}"
        )
        self.directory = None if directory is None else Path(directory)
        self.module, self.modules = module, tuple(modules)
        self.full_checkpoint = None if full_checkpoint is None else dict(full_checkpoint)


class AbsentModule(torch.nn.Module):
    """The stand-in for a network a slim checkpoint does not hold: no parameters, no state; calling it or reading
    any of the network's attributes (``learner.value.ensemble_size``) raises :class:`MissingModuleError`.

    Args:
        name: which of :data:`MODULES` it stands for.
        directory: the checkpoint it was loaded from.
        modules: the networks that checkpoint holds.
        full_checkpoint: the checkpoint's ``"full_checkpoint"`` record, or ``None``.
    """

    def __init__(self, name: str, directory: str | os.PathLike[str] | None, modules: Sequence[str],
                 full_checkpoint: Mapping[str, Any] | None) -> None:
        super().__init__()
        self.module_name = name
        self.directory = None if directory is None else str(directory)
        self.held_modules = tuple(modules)
        self.full_checkpoint = None if full_checkpoint is None else dict(full_checkpoint)

    def missing(self, needed_for: str) -> MissingModuleError:
        """The error to raise when ``needed_for`` (e.g. ``"Critic.value_quantiles"``) needs this network."""
        return MissingModuleError(self.directory, self.module_name, self.held_modules, self.full_checkpoint,
                                  needed_for)

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        raise self.missing(f"calling learner.{self.module_name}")

    def __getattr__(self, name: str) -> Any:
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name.startswith("_") or "module_name" not in self.__dict__:
                raise
            raise self.missing(f"learner.{self.module_name}.{name}") from None

    def extra_repr(self) -> str:
        return f"{self.module_name!r} (not in the slim checkpoint {self.directory})"


def absent_modules(learner: torch.nn.Module) -> tuple[str, ...]:
    """The networks of :data:`MODULES` that ``learner`` lacks (loaded from a slim checkpoint), in that order."""
    return tuple(name for name in MODULES if isinstance(getattr(learner, name, None), AbsentModule))


def require_modules(learner: torch.nn.Module, names: Sequence[str], needed_for: str) -> None:
    """Raise :class:`MissingModuleError` if ``learner`` lacks one of ``names`` (it came from a slim checkpoint).

    Args:
        learner: a ``YOEOLearner``.
        names: the networks ``needed_for`` uses.
        needed_for: what needs them, for the message (``"ActorPolicy"``, ``"Critic.value_quantiles"``).
    """
    for name in names:
        module = getattr(learner, name, None)
        if isinstance(module, AbsentModule):
            raise module.missing(needed_for)


def _checked_module_list(modules: Sequence[str], where: str) -> tuple[str, ...]:
    """``modules`` as a tuple in :data:`MODULES` order, after checking they are known, distinct and not none."""
    if isinstance(modules, str) or not all(isinstance(m, str) for m in modules):
        raise ValueError(f"{where}: modules must be a list of network names, got {modules!r}")
    unknown = sorted(set(modules) - set(MODULES))
    if unknown or not modules or len(set(modules)) != len(modules):
        raise ValueError(f"{where}: modules must be distinct names among {', '.join(MODULES)} (at least one), "
                         f"got {list(modules)!r}")
    return tuple(name for name in MODULES if name in modules)


@dataclass
class DatasetRecord:
    """Which dataset a model was trained on, enough to find it again and to recognise it.

    Attributes:
        id: the dataset's name (Minari id, file stem or a user label).
        sha256: ``EpisodeDataset.sha256()`` of the episodes.
        num_transitions: number of (s, a) pairs.
        source: where it came from, e.g. ``{"format": "minari", "id": ...}`` or
            ``{"format": "d4rl_hdf5", "path": ..., "sha256": ...}`` (``EpisodeDataset.metadata["loaded_from"]``).
    """

    id: str
    sha256: str
    num_transitions: int
    source: dict[str, Any] | None = None

    @classmethod
    def from_dataset(cls, dataset: Any) -> "DatasetRecord":
        """The record of an ``EpisodeDataset`` (its source from ``metadata["loaded_from"]`` when present)."""
        source = dataset.metadata.get("loaded_from") or dataset.metadata.get("source")
        source = dict(source) if source else None
        if source is not None and source.get("format") == "d4rl_hdf5":
            for key in ("terminal_next_observation",):
                if key in dataset.metadata and key not in source:
                    source[key] = dataset.metadata[key]
            source.setdefault("env_id", dataset.env_id)
        return cls(str(dataset.dataset_id), dataset.sha256(), int(dataset.num_transitions), source)

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "sha256": self.sha256, "num_transitions": self.num_transitions, "source": self.source}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "DatasetRecord":
        try:
            return cls(str(data["id"]), str(data["sha256"]), int(data["num_transitions"]), data.get("source"))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"a dataset record needs id, sha256 and num_transitions, got {dict(data)!r}") from exc


@dataclass
class CheckpointMetadata:
    """Everything in ``config.json`` besides the learner's configuration and the file checksums.

    Attributes:
        env_id: Gymnasium id of the environment.
        observation_space / action_space: the environment's spaces (``None`` if unknown: flat observations of the
            learner's size, actions in [-1, 1]).
        adapter: JSON of the observation adapter (``{"type": "identity"}``: observations are flat already).
        dataset: the training data.
        training: progress and timings (steps done, seconds, ...), free-form JSON.
        extra: anything else, free-form JSON.
        versions: package versions at save time (filled by ``save_checkpoint``; read back by ``load_checkpoint``).
    """

    env_id: str | None = None
    observation_space: gym.Space | None = None
    action_space: gym.Space | None = None
    adapter: dict[str, Any] = field(default_factory=lambda: {"type": "identity"})
    dataset: DatasetRecord | None = None
    training: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str | None] = field(default_factory=dict)

    @classmethod
    def coerce(cls, value: "CheckpointMetadata | Mapping[str, Any] | None") -> "CheckpointMetadata":
        """Accept a ``CheckpointMetadata``, ``None`` or a dict of its fields (spaces as objects or JSON)."""
        if value is None:
            return cls()
        if isinstance(value, CheckpointMetadata):
            return value
        known = {"env_id", "observation_space", "action_space", "adapter", "dataset", "training", "extra", "versions"}
        unknown = set(value) - known
        if unknown:
            raise ValueError(f"unknown checkpoint metadata key(s) {sorted(unknown)}; known: {sorted(known)}")
        data = dict(value)
        for key in ("observation_space", "action_space"):
            if isinstance(data.get(key), Mapping):
                data[key] = space_from_json(dict(data[key]))
        if isinstance(data.get("dataset"), Mapping):
            data["dataset"] = DatasetRecord.from_json(data["dataset"])
        if data.get("adapter") is None:
            data.pop("adapter", None)
        return cls(**data)

    def to_json(self) -> dict[str, Any]:
        return {
            "env_id": self.env_id,
            "observation_space": None if self.observation_space is None else space_to_json(self.observation_space),
            "action_space": None if self.action_space is None else space_to_json(self.action_space),
            "adapter": dict(self.adapter),
            "dataset": None if self.dataset is None else self.dataset.to_json(),
            "training": self.training,
            "extra": self.extra,
        }


def package_versions() -> dict[str, str | None]:
    """Versions of the packages a checkpoint depends on."""
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("torch", "numpy", "gymnasium", "safetensors"):
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = None
    versions["yoeo_policies"] = package_version()
    return versions


# --------------------------------------------------------------------------------------------------- saving


def _model_tensors(learner: YOEOLearner, modules: Sequence[str] = MODULES) -> dict[str, torch.Tensor]:
    return {
        f"{name}.{key}": value.detach().to("cpu").contiguous()
        for name in modules
        for key, value in getattr(learner, name).state_dict().items()
    }


class OptimizedLearner(Protocol):
    """What optimiser saving and restoring use of a learner (``YOEOLearner`` and ``BCLearner`` have it)."""

    @property
    def optimizers(self) -> dict[str, torch.optim.Optimizer]: ...

    def make_optimizers(self, capturable: bool = False) -> None: ...


def optimizer_payload(learner: OptimizedLearner) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Optimiser tensors (``{name}.{param}.{key}``) and the JSON rest (param groups, non-tensor state)."""
    tensors: dict[str, torch.Tensor] = {}
    groups: dict[str, Any] = {}
    for name, optimizer in learner.optimizers.items():
        state = optimizer.state_dict()
        scalars: dict[str, dict[str, Any]] = {}
        for param_id, entries in state["state"].items():
            for key, value in entries.items():
                if isinstance(value, torch.Tensor):
                    tensors[f"{name}.{param_id}.{key}"] = value.detach().to("cpu").contiguous()
                else:
                    scalars.setdefault(str(param_id), {})[key] = value
        param_groups = [
            {k: (v.item() if isinstance(v, torch.Tensor) else v) for k, v in group.items()}
            for group in state["param_groups"]
        ]
        groups[name] = {"param_groups": param_groups, "scalar_state": scalars}
    return tensors, groups


def _file_entry(path: Path) -> dict[str, Any]:
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


def _write_bytes(path: Path, data: bytes) -> None:
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def _is_checkpoint(directory: Path) -> bool:
    try:
        config = json.loads((directory / CONFIG_FILE).read_text())
        return config.get("format", {}).get("name") == FORMAT_NAME
    except (OSError, ValueError, AttributeError):
        return False


def save_checkpoint(
    directory: str | os.PathLike[str],
    learner: YOEOLearner,
    metadata: CheckpointMetadata | Mapping[str, Any] | None = None,
    include_optimizer: bool = False,
    modules: Sequence[str] | None = None,
    storage_dtype: str = "float32",
) -> Path:
    """Write ``learner`` and ``metadata`` as a checkpoint directory, atomically.

    Args:
        directory: the checkpoint directory. An existing checkpoint there is replaced; any other non-empty
            directory is refused.
        learner: the networks (and, with ``include_optimizer``, the optimisers) to save.
        metadata: environment, spaces, adapter, dataset and progress (a dict of ``CheckpointMetadata`` fields is
            accepted).
        include_optimizer: also write ``optimizer.safetensors`` so that training can resume (full checkpoints
            only).
        modules: the networks to write (recorded as ``"modules"`` in ``config.json``); default every network the
            learner has: all of :data:`MODULES`, or those a learner loaded from a slim checkpoint holds (its
            ``"full_checkpoint"`` record is carried over). Fewer than all four make a slim checkpoint.
        storage_dtype: ``"float16"`` stores the network tensors in half precision (recorded as
            ``"storage_dtype"``, loaded back as float32), as :func:`slim_checkpoint` does; not with
            ``include_optimizer``.

    Returns:
        the directory.

    Raises:
        MissingModuleError: ``modules`` names a network the learner lacks (it came from a slim checkpoint).
        ValueError: unknown module names, ``include_optimizer`` for a slim or float16 checkpoint, an unknown
            ``storage_dtype`` or values beyond its range.
    """
    check_storage_dtype(storage_dtype)
    absent = absent_modules(learner)
    if modules is None:
        modules = tuple(name for name in MODULES if name not in absent)
    modules = _checked_module_list(modules, "save_checkpoint")
    require_modules(learner, modules, "save_checkpoint")
    if include_optimizer and modules != MODULES:
        raise ValueError(f"a slim checkpoint (modules {', '.join(modules)}) holds no optimiser state: it cannot "
                         "resume training; save all networks to include the optimisers")
    entries = {
        "algorithm": "yoeo",
        "yoeo_config": learner.config.to_dict(),
        "dims": {"obs_dim": int(learner.obs_dim), "act_dim": int(learner.act_dim)},
        **CheckpointMetadata.coerce(metadata).to_json(),
        "modules": list(modules),
    }
    if modules != MODULES:
        full = next((getattr(learner, name).full_checkpoint for name in absent), None)
        entries["full_checkpoint"] = full
    tensors = stored_tensors(_model_tensors(learner, modules), storage_dtype, Path(directory), include_optimizer)
    if storage_dtype != "float32":
        entries["storage_dtype"] = storage_dtype
    return write_checkpoint(directory, entries, tensors, optimizer_payload(learner) if include_optimizer else None)


def stored_tensors(tensors: Mapping[str, torch.Tensor], storage_dtype: str, directory: Path,
                   include_optimizer: bool = False) -> dict[str, torch.Tensor]:
    """``tensors`` as a checkpoint in ``storage_dtype`` stores them (see :func:`save_checkpoint`)."""
    if storage_dtype == "float32":
        return dict(tensors)
    if include_optimizer:
        raise ValueError(f"a {storage_dtype} checkpoint holds no optimiser state: training resumes from float32 "
                         "tensors only")
    return _stored_as(tensors, storage_dtype, directory)


def write_checkpoint(
    directory: str | os.PathLike[str],
    entries: Mapping[str, Any],
    model_tensors: Mapping[str, torch.Tensor],
    optimizer: tuple[Mapping[str, torch.Tensor], Mapping[str, Any]] | None = None,
) -> Path:
    """Write a checkpoint directory of any algorithm, atomically: a reader sees the old directory or the new one.

    Args:
        directory: the checkpoint directory. An existing checkpoint there is replaced; any other non-empty
            directory is refused.
        entries: the algorithm's part of ``config.json`` (``algorithm``, its configuration, ``dims`` and the
            ``CheckpointMetadata.to_json()`` entries); ``format``, ``versions``, ``optimizer`` and ``files`` are
            added here.
        model_tensors: the tensors of ``model.safetensors`` (on the CPU, contiguous).
        optimizer: optimiser tensors for ``optimizer.safetensors`` and their JSON rest, or ``None``.

    Returns:
        the directory.
    """
    directory = Path(directory)
    reserved = {"format", "versions", "optimizer", "files"} & set(entries)
    if reserved:
        raise ValueError(f"checkpoint entries {sorted(reserved)} are written by write_checkpoint itself")
    if directory.exists() and (not directory.is_dir() or (any(directory.iterdir()) and not _is_checkpoint(directory))):
        raise CheckpointError(f"{directory} exists and is not a yoeo-policies checkpoint; refusing to overwrite it")

    def fill(staging: Path) -> None:
        files: dict[str, Any] = {}
        _write_bytes(staging / MODEL_FILE, safetensors_save(dict(model_tensors), metadata=_SAFETENSORS_METADATA))
        files[MODEL_FILE] = _file_entry(staging / MODEL_FILE)
        optimizer_json = None
        if optimizer is not None:
            tensors, optimizer_json = optimizer
            _write_bytes(staging / OPTIMIZER_FILE, safetensors_save(dict(tensors), metadata=_SAFETENSORS_METADATA))
            files[OPTIMIZER_FILE] = _file_entry(staging / OPTIMIZER_FILE)
        atomic_write_json(staging / CONFIG_FILE, {
            "format": {"name": FORMAT_NAME, "version": FORMAT_VERSION},
            **entries,
            "versions": package_versions(),
            "optimizer": optimizer_json,
            "files": files,
        })

    return replace_directory(directory, fill)


# --------------------------------------------------------------------------------------------------- loading


def checkpoint_algorithm(config: Mapping[str, Any]) -> str:
    """The algorithm a checkpoint's ``config.json`` records: ``"yoeo"`` (also when absent, as in checkpoints
    written before BC existed) or ``"bc"``.

    Raises:
        CheckpointError: an algorithm this version does not know.
    """
    algorithm = config.get("algorithm", "yoeo")
    if algorithm not in ALGORITHMS:
        raise CheckpointError(
            f"the checkpoint records algorithm {algorithm!r}; this yoeo_policies "
            f"({package_versions()['yoeo_policies']}) reads {', '.join(map(repr, ALGORITHMS))}"
        )
    return algorithm


def read_config(directory: str | os.PathLike[str], algorithm: str | None = None) -> dict[str, Any]:
    """The checked ``config.json`` of a checkpoint (format name and version, algorithm and entries verified).

    Args:
        directory: the checkpoint directory.
        algorithm: the algorithm the caller reads; ``None`` accepts any known one.

    Raises:
        AlgorithmMismatchError: the checkpoint is of another algorithm than ``algorithm``.
        CheckpointError: missing, unreadable, of another format or version, or incomplete.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"no checkpoint directory at {directory}")
    path = directory / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"{directory} is not a checkpoint: {CONFIG_FILE} is missing")
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CheckpointError(f"{path} is not valid JSON ({exc}); the checkpoint is corrupted") from exc
    fmt = config.get("format") if isinstance(config, dict) else None
    if not isinstance(fmt, dict) or fmt.get("name") != FORMAT_NAME:
        raise CheckpointError(f"{path} is not a {FORMAT_NAME} config (format: {fmt!r})")
    if fmt.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{directory} has checkpoint format version {fmt.get('version')!r}; this yoeo_policies "
            f"({package_versions()['yoeo_policies']}) reads version {FORMAT_VERSION} only"
        )
    try:
        found = checkpoint_algorithm(config)
    except CheckpointError as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    if algorithm is not None and found != algorithm:
        raise AlgorithmMismatchError(directory, found, algorithm)
    for key in (ALGORITHMS[found], "dims", "files"):
        if key not in config:
            raise CheckpointError(f"{path} lacks the {key!r} entry; the checkpoint is incomplete")
    return config


def checkpoint_modules(config: Mapping[str, Any], directory: str | os.PathLike[str] | None = None) -> tuple[str, ...]:
    """The YOEO networks a checkpoint's ``config.json`` says its ``model.safetensors`` holds, in :data:`MODULES`
    order: its ``"modules"`` entry, or all four for checkpoints written before the entry existed.

    Raises:
        CheckpointError: a malformed ``"modules"`` entry.
    """
    if "modules" not in config:
        return MODULES
    try:
        return _checked_module_list(config["modules"], f"{Path(directory or '.') / CONFIG_FILE}")
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{exc}; the checkpoint is corrupted") from None


@dataclass(frozen=True)
class CheckpointContents:
    """What a checkpoint holds, read from its ``config.json`` (see :func:`checkpoint_contents`).

    Attributes:
        algorithm: ``"yoeo"`` or ``"bc"``.
        modules: the networks in ``model.safetensors`` (YOEO: names of :data:`MODULES`; BC: ``("policy",)``).
        omitted: YOEO networks left out (empty for a full checkpoint and for BC).
        optimizer_state: it has ``optimizer.safetensors`` (it can resume training).
        full_checkpoint: for a checkpoint made by :func:`slim_checkpoint`, where the full one was and the
            checksums of its files; else ``None``.
        storage_dtype: the dtype of the stored network tensors (:data:`STORAGE_DTYPES`).
    """

    algorithm: str
    modules: tuple[str, ...]
    omitted: tuple[str, ...]
    optimizer_state: bool
    full_checkpoint: dict[str, Any] | None
    storage_dtype: str = "float32"

    @property
    def slim(self) -> bool:
        """It holds only what its policies need: no value ensemble (YOEO) and no optimiser state."""
        return not self.optimizer_state and not {"value", "value_target"} & set(self.modules)

    def to_json(self) -> dict[str, Any]:
        """The ``contents`` entry of a registry manifest."""
        return {"slim": self.slim, "algorithm": self.algorithm, "modules": list(self.modules),
                "omitted": list(self.omitted), "optimizer_state": self.optimizer_state,
                "full_checkpoint": self.full_checkpoint, "storage_dtype": self.storage_dtype}


def checkpoint_contents(config: Mapping[str, Any], directory: str | os.PathLike[str] | None = None
                        ) -> CheckpointContents:
    """What a checked ``config.json`` (see :func:`read_config`) says its checkpoint holds.

    Raises:
        CheckpointError: an unknown algorithm, a malformed ``"modules"`` entry or an unknown storage dtype.
    """
    algorithm = checkpoint_algorithm(config)
    files = config.get("files") if isinstance(config.get("files"), Mapping) else {}
    full = config.get("full_checkpoint")
    full = dict(full) if isinstance(full, Mapping) else None
    if algorithm == "yoeo":
        modules = checkpoint_modules(config, directory)
        omitted = tuple(name for name in MODULES if name not in modules)
    else:
        modules, omitted = ("policy",), ()
    return CheckpointContents(algorithm, modules, omitted, OPTIMIZER_FILE in files, full,
                              storage_dtype(config, directory))


def read_metadata(directory: str | os.PathLike[str]) -> CheckpointMetadata:
    """The metadata of a checkpoint of any algorithm, without loading any tensor."""
    return metadata_from_config(read_config(directory), Path(directory))


def metadata_from_config(config: dict[str, Any], directory: Path) -> CheckpointMetadata:
    """The ``CheckpointMetadata`` of a checked ``config.json`` (see :func:`read_config`) of ``directory``."""
    try:
        meta = CheckpointMetadata.coerce({k: config.get(k) for k in ("env_id", "observation_space", "action_space",
                                                                      "adapter", "dataset")})
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{directory / CONFIG_FILE} has malformed metadata: {exc}") from exc
    meta.training = dict(config.get("training") or {})
    meta.extra = dict(config.get("extra") or {})
    meta.versions = dict(config.get("versions") or {})
    return meta


def read_tensors(directory: Path, name: str, files: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """The tensors of safetensors file ``name`` after checking its size and sha256 against ``files`` (the
    ``config.json`` entry)."""
    path = directory / name
    entry = files.get(name)
    if not isinstance(entry, Mapping) or "sha256" not in entry:
        raise CheckpointError(f"{directory / CONFIG_FILE} records no checksum for {name}")
    if not path.is_file():
        raise CheckpointError(f"{path} is missing; the checkpoint is incomplete")
    data = path.read_bytes()
    if "bytes" in entry and len(data) != entry["bytes"]:
        raise CheckpointError(
            f"{path} has {len(data)} bytes, {CONFIG_FILE} records {entry['bytes']}: the file is truncated or altered"
        )
    digest = hashlib.sha256(data).hexdigest()
    if digest != entry["sha256"]:
        raise CheckpointError(
            f"{path} has sha256 {digest}, {CONFIG_FILE} records {entry['sha256']}: the file is corrupted or altered"
        )
    try:
        return safetensors_load(data)
    except Exception as exc:  # safetensors raises its own error types for malformed headers
        raise CheckpointError(f"{path} is not a readable safetensors file: {exc}") from exc


def storage_dtype(config: Mapping[str, Any], directory: str | os.PathLike[str] | None = None) -> str:
    """The dtype the checkpoint stores its network tensors in (``"float32"`` when ``config.json`` records none).

    Raises:
        CheckpointError: a recorded value that is not one of :data:`STORAGE_DTYPES`.
    """
    value = config.get("storage_dtype", "float32")
    if value not in STORAGE_DTYPES:
        where = f"{Path(directory) / CONFIG_FILE} records" if directory is not None else "got"
        raise CheckpointError(f"{where} storage_dtype {value!r}; known: {', '.join(STORAGE_DTYPES)}")
    return value


def check_storage_dtype(value: Any) -> str:
    """``value`` if it is one of :data:`STORAGE_DTYPES` (a dtype to store a slim copy in), else ``ValueError``."""
    if value not in STORAGE_DTYPES:
        raise ValueError(f"storage_dtype must be one of {', '.join(STORAGE_DTYPES)}, got {value!r}")
    return value


def read_model_tensors(directory: Path, config: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """The tensors of ``model.safetensors`` (checksum verified), each of the storage dtype ``config.json`` records.

    Raises:
        CheckpointError: a damaged file, or a floating tensor of another dtype than the recorded one.
    """
    tensors = read_tensors(directory, MODEL_FILE, config["files"])
    expected = storage_dtype(config, directory)
    wrong = sorted(f"{k} ({str(v.dtype).removeprefix('torch.')})" for k, v in tensors.items()
                   if v.is_floating_point() and v.dtype != STORAGE_DTYPES[expected])
    if wrong:
        raise CheckpointError(f"{directory / MODEL_FILE} holds tensors that are not {expected}, the storage dtype its "
                              f"{CONFIG_FILE} records: {wrong[:5]}; the checkpoint is altered")
    return tensors


def load_module_state(module: torch.nn.Module, prefix: str, tensors: Mapping[str, torch.Tensor], path: Path) -> None:
    """Load the ``prefix.*`` tensors into ``module`` after checking that the names and shapes are exactly its own.

    Raises:
        CheckpointError: missing, unexpected or differently shaped tensors (``path`` names the file).
    """
    expected = module.state_dict()
    given = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    wrong = [
        f"{prefix}.{k}: file {tuple(given[k].shape)} vs model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in given and tuple(given[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing {[f'{prefix}.{k}' for k in missing][:5]}")
        if unexpected:
            parts.append(f"unexpected {[f'{prefix}.{k}' for k in unexpected][:5]}")
        if wrong:
            parts.append(f"shape mismatch {wrong[:5]}")
        raise CheckpointError(f"{path} does not match the networks its {CONFIG_FILE} describes: {'; '.join(parts)}")
    module.load_state_dict(given, strict=True)


def restore_optimizers(learner: OptimizedLearner, config: Mapping[str, Any], tensors: Mapping[str, torch.Tensor],
                       path: Path, capturable: bool) -> None:
    """Recreate the learner's optimisers and load their state: ``tensors`` from ``path`` (optimizer.safetensors)
    and the JSON rest from ``config["optimizer"]``.

    Raises:
        CheckpointError: no or mismatching optimiser state.
    """
    saved = config.get("optimizer")
    if not isinstance(saved, Mapping):
        raise CheckpointError(f"{path.parent / CONFIG_FILE} has no optimizer hyperparameters")
    learner.make_optimizers(capturable=capturable)
    for name, optimizer in learner.optimizers.items():
        if name not in saved:
            raise CheckpointError(f"{path} has no state for optimizer {name!r}")
        fresh = optimizer.state_dict()
        state: dict[int, dict[str, Any]] = {}
        for key, value in tensors.items():
            opt_name, param_id, entry = key.split(".", 2)
            if opt_name == name:
                state.setdefault(int(param_id), {})[entry] = value
        for param_id, entries in saved[name].get("scalar_state", {}).items():
            state.setdefault(int(param_id), {}).update(entries)
        groups = []
        for new, old in zip(fresh["param_groups"], saved[name]["param_groups"]):
            group = {**old, "params": new["params"], "capturable": new["capturable"], "fused": new.get("fused")}
            if isinstance(group.get("betas"), list):
                group["betas"] = tuple(group["betas"])
            groups.append(group)
        if len(groups) != len(fresh["param_groups"]):
            raise CheckpointError(f"{path}: optimizer {name!r} has a different number of parameter groups")
        try:
            optimizer.load_state_dict({"state": state, "param_groups": groups})
        except (ValueError, RuntimeError, KeyError) as exc:
            raise CheckpointError(f"{path}: cannot restore optimizer {name!r}: {exc}") from exc


def load_checkpoint(
    directory: str | os.PathLike[str],
    device: str | torch.device = "cpu",
    load_optimizer: bool = False,
    capturable: bool = False,
) -> tuple[YOEOLearner, CheckpointMetadata]:
    """Rebuild the learner and its metadata from a checkpoint directory.

    Args:
        directory: a directory written by :func:`save_checkpoint`.
        device: where the networks go.
        load_optimizer: also restore the optimisers from ``optimizer.safetensors`` (which must exist).
        capturable: create the restored optimisers capturable (CUDA-graph training).

    A slim checkpoint gives a learner whose left-out networks are :class:`AbsentModule` placeholders (see
    :func:`absent_modules`); using one raises :class:`MissingModuleError`.

    Raises:
        AlgorithmMismatchError: a checkpoint of another algorithm (a behaviour-cloning baseline).
        MissingModuleError: ``load_optimizer`` for a slim checkpoint (it cannot resume training).
        CheckpointError: missing directory or file, unreadable JSON, other format version, sha256 or size
            mismatch (truncated or altered file), tensors that do not fit the configured networks or that
            ``"modules"`` does not list.
    """
    directory = Path(directory)
    config = read_config(directory, algorithm="yoeo")
    metadata = metadata_from_config(config, directory)
    try:
        yoeo_config = YOEOConfig.from_dict(config["yoeo_config"])
        obs_dim, act_dim = int(config["dims"]["obs_dim"]), int(config["dims"]["act_dim"])
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{directory / CONFIG_FILE} has an invalid configuration: {exc}") from exc
    modules = checkpoint_modules(config, directory)
    full = config.get("full_checkpoint") if isinstance(config.get("full_checkpoint"), Mapping) else None
    if load_optimizer and modules != MODULES:
        missing = next(name for name in MODULES if name not in modules)
        raise MissingModuleError(directory, missing, modules, full,
                                 "resuming training (load_checkpoint(load_optimizer=True))")
    tensors = read_model_tensors(directory, config)
    learner = YOEOLearner(obs_dim, act_dim, yoeo_config)
    stray = sorted(k for k in tensors if k.split(".", 1)[0] not in MODULES)
    if stray:
        raise CheckpointError(f"{directory / MODEL_FILE} holds tensors of no known network: {stray[:5]}")
    unlisted = sorted(k for k in tensors if k.split(".", 1)[0] not in modules)
    if unlisted:
        raise CheckpointError(f"{directory / MODEL_FILE} holds tensors of networks its {CONFIG_FILE} does not list "
                              f"under 'modules' ({', '.join(modules)}): {unlisted[:5]}; the checkpoint is altered")
    for name in MODULES:
        if name in modules:
            load_module_state(getattr(learner, name), name, tensors, directory / MODEL_FILE)
        else:
            setattr(learner, name, AbsentModule(name, directory, modules, full))
    learner.to(device)
    if load_optimizer:
        optimizer_tensors = read_tensors(directory, OPTIMIZER_FILE, config["files"])
        restore_optimizers(learner, config, optimizer_tensors, directory / OPTIMIZER_FILE, capturable)
    return learner, metadata


# --------------------------------------------------------------------------------------------------- slim copies


def _stored_as(tensors: Mapping[str, torch.Tensor], dtype: str, source: Path) -> dict[str, torch.Tensor]:
    """The floating tensors cast to ``dtype`` (contiguous, on the CPU); refuses values the cast would make infinite."""
    target = STORAGE_DTYPES[dtype]
    out: dict[str, torch.Tensor] = {}
    for key, value in tensors.items():
        if not value.is_floating_point() or value.dtype == target:
            out[key] = value
            continue
        cast = value.to(target).contiguous()
        if bool((torch.isinf(cast) & torch.isfinite(value)).any()):
            largest = float(value[torch.isfinite(value)].abs().max())
            raise ValueError(f"{source / MODEL_FILE}: {key} holds values up to {largest:.6g} in magnitude, beyond "
                             f"{dtype}'s range ({torch.finfo(target).max:.6g}); keep it as float32")
        out[key] = cast
    return out


def _display_path(path: Path) -> str:
    """An absolute path with the home directory written as ``~`` (no user's machine path in shipped files)."""
    resolved = path.resolve()
    try:
        return str(Path("~") / resolved.relative_to(Path.home().resolve()))
    except (ValueError, RuntimeError):
        return str(resolved)


def slim_checkpoint(
    source: str | os.PathLike[str],
    destination: str | os.PathLike[str],
    modules: Sequence[str] | None = None,
    storage_dtype: str = "float32",
    source_label: str | None = None,
) -> Path:
    """Write a slim copy of a checkpoint: only the networks its policies need, no optimiser state, atomically.

    For a YOEO checkpoint the copy holds ``modules`` (default :data:`SLIM_MODULES`: ``q`` for the non-parametric
    policy and the critic's Q values, ``actor`` for the actor policy) and leaves out ``value`` and
    ``value_target``. A behaviour-cloning checkpoint holds one network, which is kept; only its optimiser state (if
    any) is left out. ``config.json`` keeps every entry of the source, records the networks under ``"modules"``
    (YOEO) and, under ``"full_checkpoint"``, the source's path (home as ``~``), the sha256 and size of its files
    and its package versions. A slim source keeps the full checkpoint it records.

    Args:
        source: a checkpoint directory, or a training output directory holding ``checkpoint/``.
        destination: the new checkpoint directory (an existing checkpoint there is replaced, any other non-empty
            directory is refused); not the source.
        modules: YOEO only: the networks to keep, a non-empty subset of :data:`SLIM_MODULES`.
        storage_dtype: ``"float32"`` keeps the tensors bit for bit; ``"float16"`` rounds them to half precision
            (half the size; recorded as ``"storage_dtype"``, loaded back as float32). The rounding moves a policy's
            actions slightly (the non-parametric policy may pick another candidate): score the copy, not the source.
        source_label: how ``"full_checkpoint"`` names the source instead of its path (e.g. a path relative to a
            suite directory, so that a published copy names no machine's directories).

    Returns:
        the destination, verified to load.

    Raises:
        CheckpointError: the source is missing, damaged or lacks a requested network.
        ValueError: unknown or non-slim ``modules``, ``modules`` for a BC checkpoint, destination = source, an
            unknown ``storage_dtype``, or a tensor with values beyond float16's range.
    """
    check_storage_dtype(storage_dtype)
    source = Path(source)
    if (source / "checkpoint").is_dir() and not (source / CONFIG_FILE).is_file():
        source = source / "checkpoint"
    destination = Path(destination)
    if destination.resolve() == source.resolve():
        raise ValueError(f"slim_checkpoint writes a copy: the destination {destination} is the source")
    config = read_config(source)
    algorithm = checkpoint_algorithm(config)
    if algorithm == "yoeo":
        keep = _checked_module_list(SLIM_MODULES if modules is None else modules, "slim_checkpoint")
        extra = [name for name in keep if name not in SLIM_MODULES]
        if extra:
            raise ValueError(f"slim_checkpoint keeps only networks of {', '.join(SLIM_MODULES)}; {', '.join(extra)} "
                             "serve training (copy the full checkpoint instead)")
        held = checkpoint_modules(config, source)
        lacking = [name for name in keep if name not in held]
        if lacking:
            raise CheckpointError(f"{source} holds {', '.join(held)} only, not {', '.join(lacking)}: it is a slim "
                                  f"checkpoint already; {_describe_full_checkpoint(config.get('full_checkpoint'))}")
        load_checkpoint(source)  # every checksum and shape, before anything is written
    else:
        if modules is not None:
            raise ValueError(f"{source} is a behaviour-cloning checkpoint with one network; modules= applies to "
                             "YOEO checkpoints only")
        from .bc import load_bc_checkpoint  # bc imports this module

        load_bc_checkpoint(source)
        keep = ()
    tensors = read_model_tensors(source, config)
    if algorithm == "yoeo":
        tensors = {key: value for key, value in tensors.items() if key.split(".", 1)[0] in keep}
    tensors = _stored_as(tensors, storage_dtype, source)
    full = config.get("full_checkpoint")
    if not isinstance(full, Mapping):
        full = {"path": source_label or _display_path(source), "files": config["files"],
                "versions": config.get("versions")}
    entries = {key: value for key, value in config.items()
               if key not in ("format", "versions", "optimizer", "files", "storage_dtype")}
    if storage_dtype != "float32":
        entries["storage_dtype"] = storage_dtype
    entries["full_checkpoint"] = dict(full)
    if algorithm == "yoeo":
        entries["modules"] = list(keep)
    write_checkpoint(destination, entries, tensors)
    if algorithm == "yoeo":
        load_checkpoint(destination)
    else:
        load_bc_checkpoint(destination)
    return destination
