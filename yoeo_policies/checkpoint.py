"""The checkpoint directory: ``config.json`` + ``model.safetensors`` (+ ``optimizer.safetensors``), no pickle.

``config.json`` holds the format name and version, the algorithm (``"yoeo"``, or ``"bc"`` for the behaviour-cloning
baseline of :mod:`yoeo_policies.bc`; checkpoints without the entry are YOEO's) and its configuration
(``yoeo_config`` or ``bc_config``), the environment id, the observation and action spaces (see
:mod:`yoeo_policies.spaces`), the observation adapter, the dataset the model was trained on (id, sha256, size,
where to find it), the network dimensions, package versions, training progress and the sha256 and size of every
tensor file. A YOEO ``model.safetensors`` holds the state dicts of ``value``, ``value_target``, ``q`` and ``actor``
under those prefixes. ``optimizer.safetensors`` (optional, for resuming) holds the optimiser tensors; the
optimisers' hyperparameters are in ``config.json``.

:func:`save_checkpoint` / :func:`load_checkpoint` read and write YOEO learners; :func:`write_checkpoint`,
:func:`read_config`, :func:`read_tensors` and :func:`load_module_state` are the algorithm-independent parts that
:mod:`yoeo_policies.bc` builds on. A loader given another algorithm's checkpoint raises
:class:`AlgorithmMismatchError`.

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
from typing import Any, Mapping, Protocol

import gymnasium as gym
import torch
from safetensors.torch import load as safetensors_load
from safetensors.torch import save as safetensors_save

from ._io import atomic_write_json, replace_directory, sha256_file
from .algorithm import YOEOLearner
from .config import YOEOConfig
from .spaces import space_from_json, space_to_json

FORMAT_NAME = "yoeo-policies-checkpoint"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
OPTIMIZER_FILE = "optimizer.safetensors"
MODULES = ("value", "value_target", "q", "actor")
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
    for name, dist in (("torch", "torch"), ("numpy", "numpy"), ("gymnasium", "gymnasium"),
                       ("safetensors", "safetensors"), ("yoeo_policies", "yoeo-policies")):
        try:
            versions[name] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = None
    return versions


# --------------------------------------------------------------------------------------------------- saving


def _model_tensors(learner: YOEOLearner) -> dict[str, torch.Tensor]:
    return {
        f"{name}.{key}": value.detach().to("cpu").contiguous()
        for name in MODULES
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
) -> Path:
    """Write ``learner`` and ``metadata`` as a checkpoint directory, atomically.

    Args:
        directory: the checkpoint directory. An existing checkpoint there is replaced; any other non-empty
            directory is refused.
        learner: the networks (and, with ``include_optimizer``, the optimisers) to save.
        metadata: environment, spaces, adapter, dataset and progress (a dict of ``CheckpointMetadata`` fields is
            accepted).
        include_optimizer: also write ``optimizer.safetensors`` so that training can resume.

    Returns:
        the directory.
    """
    entries = {
        "algorithm": "yoeo",
        "yoeo_config": learner.config.to_dict(),
        "dims": {"obs_dim": int(learner.obs_dim), "act_dim": int(learner.act_dim)},
        **CheckpointMetadata.coerce(metadata).to_json(),
    }
    return write_checkpoint(directory, entries, _model_tensors(learner),
                            optimizer_payload(learner) if include_optimizer else None)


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

    Raises:
        AlgorithmMismatchError: a checkpoint of another algorithm (a behaviour-cloning baseline).
        CheckpointError: missing directory or file, unreadable JSON, other format version, sha256 or size
            mismatch (truncated or altered file), tensors that do not fit the configured networks.
    """
    directory = Path(directory)
    config = read_config(directory, algorithm="yoeo")
    metadata = metadata_from_config(config, directory)
    try:
        yoeo_config = YOEOConfig.from_dict(config["yoeo_config"])
        obs_dim, act_dim = int(config["dims"]["obs_dim"]), int(config["dims"]["act_dim"])
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{directory / CONFIG_FILE} has an invalid configuration: {exc}") from exc
    tensors = read_tensors(directory, MODEL_FILE, config["files"])
    learner = YOEOLearner(obs_dim, act_dim, yoeo_config)
    stray = sorted(k for k in tensors if k.split(".", 1)[0] not in MODULES)
    if stray:
        raise CheckpointError(f"{directory / MODEL_FILE} holds tensors of no known network: {stray[:5]}")
    for name in MODULES:
        load_module_state(getattr(learner, name), name, tensors, directory / MODEL_FILE)
    learner.to(device)
    if load_optimizer:
        optimizer_tensors = read_tensors(directory, OPTIMIZER_FILE, config["files"])
        restore_optimizers(learner, config, optimizer_tensors, directory / OPTIMIZER_FILE, capturable)
    return learner, metadata
