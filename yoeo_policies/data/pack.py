"""Dataset packs: an ``EpisodeDataset`` as a few checksummed safetensors part files plus ``pack.json``.

A pack is the compact, exact form of a dataset for machines without Minari or network access, and for transfers
with a per-file or per-call size limit. The directory holds::

    pack.json                   format name and version, every non-array field of the dataset (dataset id, env id,
                                adapter JSON, reference scores, metadata), the dataset's sha256(), where each array's
                                rows lie, and each part's size and sha256
    part-00000.safetensors      the arrays of all episodes, concatenated, in their own dtypes, split by rows so
    part-00001.safetensors      that no part file is larger than the part limit
    ...

The arrays are ``observations`` (every episode's ``T + 1`` rows, episode after episode), ``actions``, ``rewards``,
``terminations``, ``truncations`` (``T`` rows per episode) and ``episode_lengths`` (``T`` of each episode, int64).
Each part holds at most one row range of each array, under the array's own name. Nothing is converted, so
``read_pack(write_pack(d, ...)).sha256() == d.sha256()`` and every array comes back bit for bit with its dtype.

``spread_pack`` copies a pack's files into numbered carry directories (``PREFIX1/``, ``PREFIX2/``, ...), each under a
byte budget, for machines that take a limited number of bytes per call; copying all of them into one directory
there gives the pack back.

This module needs numpy, safetensors and the episode format only (no Minari, no Gymnasium of its own).
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import safetensors.numpy

from .._io import replace_directory
from .._version import package_version
from .episodes import Episode, EpisodeDataset

__all__ = [
    "CarryDir",
    "PACK_FORMAT",
    "PACK_MANIFEST",
    "PACK_VERSION",
    "PackCorruptError",
    "PackError",
    "PackFormatError",
    "PackMissingFileError",
    "PackPart",
    "PackSummary",
    "describe_pack",
    "is_pack",
    "read_pack",
    "spread_pack",
    "write_pack",
]

PACK_FORMAT = "yoeo-episode-pack"
PACK_VERSION = 1
PACK_MANIFEST = "pack.json"
MIB = 1 << 20

#: The arrays of a pack, in the order their rows are laid out over the parts.
ARRAY_NAMES: tuple[str, ...] = (
    "observations",
    "actions",
    "rewards",
    "terminations",
    "truncations",
    "episode_lengths",
)
_EPISODE_FIELDS = ARRAY_NAMES[:5]
# Bytes kept free in every part for the safetensors header (8-byte length + JSON naming at most one row range of
# each of the six arrays, ~100 bytes each, and a short __metadata__); write_pack checks the real size anyway.
_HEADER_RESERVE = 2048
# Temporary directories are created 0700; a finished pack is an ordinary readable directory.
_DIR_MODE = 0o755
# dtypes safetensors stores (numpy names).
_SUPPORTED_DTYPES = frozenset(
    ["bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "float16", "float32", "float64"]
)


class PackError(ValueError):
    """A pack cannot be written or read; the message names the file at fault."""


class PackFormatError(PackError):
    """``pack.json`` is not a pack manifest this reader knows (unknown format or version, missing or bad fields)."""


class PackMissingFileError(PackError, FileNotFoundError):
    """The pack directory, its ``pack.json`` or one of its parts is missing."""


class PackCorruptError(PackError):
    """A part has the wrong size or sha256, or the rebuilt dataset does not have the recorded sha256."""


@dataclass(frozen=True)
class PackPart:
    """One part file of a pack: its file name, size in bytes and sha256."""

    name: str
    size: int
    sha256: str


@dataclass(frozen=True)
class PackSummary:
    """What ``pack.json`` says about a pack (read without loading the parts).

    Attributes:
        directory: the pack directory.
        dataset_id / env_id: the dataset's.
        sha256: ``EpisodeDataset.sha256()`` of the packed dataset.
        episodes / transitions: its size.
        parts: the part files, in order.
        manifest_size: bytes of ``pack.json``.
    """

    directory: Path
    dataset_id: str
    env_id: str | None
    sha256: str
    episodes: int
    transitions: int
    parts: tuple[PackPart, ...]
    manifest_size: int

    @property
    def total_bytes(self) -> int:
        """Bytes of all files of the pack (parts and ``pack.json``)."""
        return self.manifest_size + sum(part.size for part in self.parts)


@dataclass(frozen=True)
class CarryDir:
    """One carry directory written by ``spread_pack``.

    Attributes:
        path: the directory (``PREFIX<k>``, as the prefix was given).
        files: the pack files in it.
        size: their bytes together.
        command: the shell line that copies them into the remote pack directory.
    """

    path: Path
    files: tuple[str, ...]
    size: int
    command: str


# --------------------------------------------------------------------------------------------------- writing


def _part_name(index: int) -> str:
    return f"part-{index:05d}.safetensors"


def _concatenate_field(dataset: EpisodeDataset, name: str) -> np.ndarray:
    """One field of all episodes, concatenated, refusing mixed dtypes (a common dtype would not be exact)."""
    arrays = [getattr(ep, name) for ep in dataset.episodes]
    dtypes = {arr.dtype for arr in arrays}
    if len(dtypes) != 1:
        raise PackError(
            f"dataset {dataset.dataset_id!r}: episodes store {name} in different dtypes "
            f"({sorted(str(d) for d in dtypes)}); a pack keeps one exact dtype per array, so cast them to one first"
        )
    dtype = dtypes.pop()
    if dtype.name not in _SUPPORTED_DTYPES:
        raise PackError(
            f"dataset {dataset.dataset_id!r}: {name} has dtype {dtype}, which safetensors cannot store "
            f"(supported: {sorted(_SUPPORTED_DTYPES)})"
        )
    joined = np.concatenate(arrays)
    if joined.dtype.byteorder == ">":  # safetensors is little-endian; the values (and sha256()) stay the same
        joined = joined.astype(joined.dtype.newbyteorder("<"))
    return np.ascontiguousarray(joined)


def _dataset_arrays(dataset: EpisodeDataset) -> dict[str, np.ndarray]:
    arrays = {name: _concatenate_field(dataset, name) for name in _EPISODE_FIELDS}
    arrays["episode_lengths"] = np.array([len(ep) for ep in dataset.episodes], dtype=np.int64)
    return arrays


def _plan_parts(arrays: Mapping[str, np.ndarray], part_bytes: int) -> list[list[tuple[str, int, int]]]:
    """Row ranges ``(array, start, stop)`` of each part, filled in array order, every part's data within its
    capacity; an array goes on in the next part where the current one is full."""
    capacity = part_bytes - _HEADER_RESERVE
    parts: list[list[tuple[str, int, int]]] = [[]]
    used = 0
    for name in ARRAY_NAMES:
        array = arrays[name]
        rows = int(array.shape[0])
        row_bytes = int(array.dtype.itemsize * np.prod(array.shape[1:], dtype=np.int64))
        if row_bytes > capacity:
            raise PackError(
                f"part limit of {part_bytes} bytes is too small: one row of {name} takes {row_bytes} bytes and a "
                f"part keeps {_HEADER_RESERVE} bytes for its header"
            )
        start = 0
        while start < rows:
            fit = (capacity - used) // row_bytes if row_bytes else rows - start
            if fit == 0:
                parts.append([])
                used = 0
                continue
            stop = min(rows, start + fit)
            parts[-1].append((name, start, stop))
            used += (stop - start) * row_bytes
            start = stop
    return parts


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def _dataset_fields(dataset: EpisodeDataset) -> dict[str, Any]:
    fields = {
        "dataset_id": dataset.dataset_id,
        "env_id": dataset.env_id,
        "adapter": dataset.adapter,
        "ref_min_score": None if dataset.ref_min_score is None else float(dataset.ref_min_score),
        "ref_max_score": None if dataset.ref_max_score is None else float(dataset.ref_max_score),
        "metadata": dataset.metadata,
    }
    try:
        json.dumps(fields, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise PackError(
            f"dataset {dataset.dataset_id!r}: its id, env id, adapter, reference scores and metadata must be "
            f"JSON-serialisable (finite numbers, str keys) to go into {PACK_MANIFEST}: {exc}"
        ) from exc
    return fields


def write_pack(
    dataset: EpisodeDataset,
    out_dir: str | os.PathLike[str],
    part_mib: int = 60,
    *,
    part_bytes: int | None = None,
    overwrite: bool = False,
) -> PackSummary:
    """Write ``dataset`` as a pack directory (see the module docstring), atomically.

    The pack is built in a temporary sibling directory and renamed into place, so ``out_dir`` is either absent (or
    the old pack) or the whole new pack; a failed write leaves nothing behind.

    Args:
        dataset: the dataset; each field must have one dtype over all episodes.
        out_dir: the pack directory to create.
        part_mib: largest part file in MiB (header included).
        part_bytes: largest part file in bytes; overrides ``part_mib`` (small values are for tests).
        overwrite: replace an existing pack at ``out_dir``. A directory that is not a pack is never replaced.

    Returns:
        the summary of the written pack.

    Raises:
        FileExistsError: ``out_dir`` exists and ``overwrite`` is False, or it exists and is not a pack.
        PackError: mixed or unsupported dtypes, non-JSON metadata, or a part limit too small for one row.
    """
    if part_bytes is None and (isinstance(part_mib, bool) or not isinstance(part_mib, (int, np.integer))
                               or part_mib < 1):
        raise PackError(f"part_mib must be a positive whole number of MiB, got {part_mib!r}")
    limit = int(part_bytes) if part_bytes is not None else int(part_mib) * MIB
    if limit <= _HEADER_RESERVE:
        raise PackError(f"part limit must be larger than {_HEADER_RESERVE} bytes, got {limit}")
    out_dir = Path(out_dir)
    if out_dir.exists():
        if not out_dir.is_dir() or (any(out_dir.iterdir()) and not (out_dir / PACK_MANIFEST).is_file()):
            raise FileExistsError(f"{out_dir} exists and is not a dataset pack; refusing to replace it")
        if not overwrite:
            raise FileExistsError(f"{out_dir} already exists; pass overwrite=True (--overwrite) to replace it")

    fields = _dataset_fields(dataset)
    arrays = _dataset_arrays(dataset)
    plan = _plan_parts(arrays, limit)
    source_sha256 = dataset.sha256()
    chunks: dict[str, list[dict[str, Any]]] = {name: [] for name in ARRAY_NAMES}
    parts: list[PackPart] = []

    def fill(staging: Path) -> None:
        staging.chmod(_DIR_MODE)
        for index, ranges in enumerate(plan):
            name = _part_name(index)
            tensors = {array: arrays[array][start:stop] for array, start, stop in ranges}
            data = safetensors.numpy.save(tensors, metadata={"format": PACK_FORMAT, "part": str(index)})
            if len(data) > limit:  # the header reserve is generous; this guards the arithmetic above
                raise PackError(f"{name} would be {len(data)} bytes, over the part limit of {limit}")
            _write_file(staging / name, data)
            parts.append(PackPart(name, len(data), hashlib.sha256(data).hexdigest()))
            for array, start, stop in ranges:
                chunks[array].append({"part": name, "start": start, "stop": stop})
        manifest = {
            "format": PACK_FORMAT,
            "version": PACK_VERSION,
            "created_by": f"yoeo-policies {package_version()}",
            "sha256": source_sha256,
            "episodes": len(dataset),
            "transitions": dataset.num_transitions,
            "obs_dim": dataset.obs_dim,
            "act_dim": dataset.act_dim,
            "part_limit_bytes": limit,
            "dataset": fields,
            "arrays": {
                name: {"dtype": arrays[name].dtype.name, "shape": list(arrays[name].shape), "chunks": chunks[name]}
                for name in ARRAY_NAMES
            },
            "parts": [{"name": p.name, "size": p.size, "sha256": p.sha256} for p in parts],
        }
        text = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n"
        _write_file(staging / PACK_MANIFEST, text.encode("utf-8"))

    replace_directory(out_dir, fill)
    return describe_pack(out_dir)


# --------------------------------------------------------------------------------------------------- reading


def _require(mapping: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    """``mapping[key]``, checked to be of ``kind`` (a bool is not taken for an int)."""
    if not isinstance(mapping, dict) or key not in mapping:
        raise PackFormatError(f"{where}: missing field {key!r}")
    value = mapping[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        names = " or ".join(k.__name__ for k in kinds)
        raise PackFormatError(f"{where}: field {key!r} is a {type(value).__name__}, expected {names}")
    return value


def _load_manifest(directory: Path) -> dict[str, Any]:
    """Read and check ``pack.json``: format, version and the fields the reader relies on."""
    if not directory.is_dir():
        raise PackMissingFileError(f"no dataset pack at {directory}: the directory does not exist")
    path = directory / PACK_MANIFEST
    if not path.is_file():
        raise PackMissingFileError(f"{path} not found: {directory} is not a dataset pack (or is incomplete)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PackFormatError(f"{path} is not valid JSON ({exc})") from exc
    if not isinstance(manifest, dict):
        raise PackFormatError(f"{path} holds a {type(manifest).__name__}, not a pack manifest object")
    fmt = manifest.get("format")
    if fmt != PACK_FORMAT:
        raise PackFormatError(f"{path}: unknown format {fmt!r}; this reader reads {PACK_FORMAT!r}")
    version = manifest.get("version")
    if version != PACK_VERSION:
        raise PackFormatError(
            f"{path}: {PACK_FORMAT} version {version!r} is not supported; this reader reads version {PACK_VERSION}"
        )
    where = str(path)
    _require(manifest, "sha256", str, where)
    _require(manifest, "episodes", int, where)
    _require(manifest, "transitions", int, where)
    fields = _require(manifest, "dataset", dict, where)
    _require(fields, "dataset_id", str, f"{where} (dataset)")
    _require(fields, "adapter", dict, f"{where} (dataset)")
    _require(fields, "metadata", dict, f"{where} (dataset)")
    arrays = _require(manifest, "arrays", dict, where)
    for name in ARRAY_NAMES:
        spec = _require(arrays, name, dict, f"{where} (arrays)")
        dtype = _require(spec, "dtype", str, f"{where} (arrays.{name})")
        if dtype not in _SUPPORTED_DTYPES:
            raise PackFormatError(f"{where}: arrays.{name} has unknown dtype {dtype!r}")
        _require(spec, "shape", list, f"{where} (arrays.{name})")
        for chunk in _require(spec, "chunks", list, f"{where} (arrays.{name})"):
            _require(chunk, "part", str, f"{where} (arrays.{name}.chunks)")
            _require(chunk, "start", int, f"{where} (arrays.{name}.chunks)")
            _require(chunk, "stop", int, f"{where} (arrays.{name}.chunks)")
    for entry in _require(manifest, "parts", list, where):
        name = _require(entry, "name", str, f"{where} (parts)")
        if Path(name).name != name or name in ("", ".", ".."):
            raise PackFormatError(f"{where}: part name {name!r} is not a plain file name")
        _require(entry, "size", int, f"{where} (parts)")
        _require(entry, "sha256", str, f"{where} (parts)")
    return manifest


def describe_pack(directory: str | os.PathLike[str]) -> PackSummary:
    """Summarise a pack from its ``pack.json`` (format checked; the parts are not read).

    Raises:
        PackMissingFileError: no directory or no ``pack.json``.
        PackFormatError: unknown format or version, or missing fields.
    """
    directory = Path(directory)
    manifest = _load_manifest(directory)
    return PackSummary(
        directory=directory,
        dataset_id=str(manifest["dataset"]["dataset_id"]),
        env_id=manifest["dataset"].get("env_id"),
        sha256=manifest["sha256"],
        episodes=manifest["episodes"],
        transitions=manifest["transitions"],
        parts=tuple(PackPart(p["name"], p["size"], p["sha256"]) for p in manifest["parts"]),
        manifest_size=(directory / PACK_MANIFEST).stat().st_size,
    )


def is_pack(directory: str | os.PathLike[str]) -> bool:
    """True when ``directory`` holds a ``pack.json`` (whether it is intact is for ``read_pack`` to say)."""
    return (Path(directory) / PACK_MANIFEST).is_file()


def _read_part(directory: Path, part: PackPart) -> dict[str, np.ndarray]:
    path = directory / part.name
    if not path.is_file():
        raise PackMissingFileError(
            f"{path} is missing: the pack lists it in {PACK_MANIFEST} ({part.size} bytes); copy every part "
            "of the pack into this directory"
        )
    size = path.stat().st_size
    if size != part.size:
        raise PackCorruptError(
            f"{path} has {size} bytes, {PACK_MANIFEST} records {part.size}: the file is truncated or is another "
            "pack's part"
        )
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    if digest != part.sha256:
        raise PackCorruptError(f"{path} is corrupted: sha256 {digest}, {PACK_MANIFEST} records {part.sha256}")
    try:
        return safetensors.numpy.load(data)
    except Exception as exc:  # the checksum matched, so pack.json itself describes a bad file
        raise PackCorruptError(f"{path} is not a readable safetensors file ({exc})") from exc


def _assemble(
    directory: Path, manifest: dict[str, Any], tensors: dict[str, dict[str, np.ndarray]]
) -> dict[str, np.ndarray]:
    """Join each array's row ranges from the parts, checking they tile its recorded shape and dtype."""
    where = directory / PACK_MANIFEST
    arrays: dict[str, np.ndarray] = {}
    for name in ARRAY_NAMES:
        spec = manifest["arrays"][name]
        shape = tuple(int(n) for n in spec["shape"])
        dtype = np.dtype(spec["dtype"])
        pieces: list[np.ndarray] = []
        row = 0
        for chunk in spec["chunks"]:
            part, start, stop = chunk["part"], chunk["start"], chunk["stop"]
            if part not in tensors:
                raise PackFormatError(f"{where}: arrays.{name} names part {part!r}, which is not in its parts list")
            if start != row or stop <= start:
                raise PackFormatError(f"{where}: arrays.{name} rows {start}:{stop} do not follow row {row}")
            piece = tensors[part].get(name)
            if piece is None:
                raise PackCorruptError(f"{directory / part} has no tensor {name!r} although {where} says so")
            if piece.dtype != dtype or piece.shape != (stop - start, *shape[1:]):
                raise PackCorruptError(
                    f"{directory / part}: {name} is {piece.dtype}{list(piece.shape)}, {where} records "
                    f"{dtype}{[stop - start, *shape[1:]]}"
                )
            pieces.append(piece)
            row = stop
        if row != shape[0]:
            raise PackFormatError(f"{where}: arrays.{name} chunks cover {row} rows of {shape[0]}")
        arrays[name] = pieces[0] if len(pieces) == 1 else np.concatenate(pieces)
    return arrays


def read_pack(directory: str | os.PathLike[str]) -> EpisodeDataset:
    """Load a pack written by ``write_pack``, verifying everything.

    Every part's size and sha256 are checked against ``pack.json`` before it is parsed, the row ranges must tile
    each array, and the rebuilt dataset's ``sha256()`` must equal the recorded one.

    Raises:
        PackMissingFileError: the directory, ``pack.json`` or a part is missing (the message names the file).
        PackFormatError: ``pack.json`` is not a pack manifest of a known format and version, or is inconsistent.
        PackCorruptError: a part has the wrong size or sha256, or the dataset's sha256 differs from the record.
    """
    directory = Path(directory)
    manifest = _load_manifest(directory)
    parts = [PackPart(p["name"], p["size"], p["sha256"]) for p in manifest["parts"]]
    tensors = {part.name: _read_part(directory, part) for part in parts}
    arrays = _assemble(directory, manifest, tensors)
    where = directory / PACK_MANIFEST

    lengths = arrays["episode_lengths"]
    episodes_count = int(lengths.shape[0])
    transitions = int(lengths.sum())
    if episodes_count != manifest["episodes"] or transitions != manifest["transitions"] or (lengths < 1).any():
        raise PackFormatError(
            f"{where}: episode_lengths give {episodes_count} episodes / {transitions} transitions, the manifest "
            f"records {manifest['episodes']} / {manifest['transitions']}"
        )
    if arrays["observations"].shape[0] != transitions + episodes_count:
        raise PackFormatError(
            f"{where}: {arrays['observations'].shape[0]} observation rows, expected {transitions + episodes_count} "
            "(T + 1 per episode)"
        )
    for name in _EPISODE_FIELDS[1:]:
        if arrays[name].shape[0] != transitions:
            raise PackFormatError(f"{where}: {name} has {arrays[name].shape[0]} rows, expected {transitions}")

    ends = np.cumsum(lengths)
    starts = ends - lengths
    episodes: list[Episode] = []
    try:
        for k, (start, end) in enumerate(zip(starts.tolist(), ends.tolist())):
            episodes.append(
                Episode(
                    observations=arrays["observations"][start + k : end + k + 1],
                    actions=arrays["actions"][start:end],
                    rewards=arrays["rewards"][start:end],
                    terminations=arrays["terminations"][start:end],
                    truncations=arrays["truncations"][start:end],
                )
            )
    except ValueError as exc:
        raise PackCorruptError(f"{directory}: episode {len(episodes)} is not valid ({exc})") from exc
    fields = manifest["dataset"]
    dataset = EpisodeDataset(
        episodes,
        env_id=fields.get("env_id"),
        dataset_id=fields["dataset_id"],
        adapter=fields["adapter"],
        ref_min_score=fields.get("ref_min_score"),
        ref_max_score=fields.get("ref_max_score"),
        metadata=fields["metadata"],
    )
    actual = dataset.sha256()
    if actual != manifest["sha256"]:
        raise PackCorruptError(
            f"{directory}: the rebuilt dataset has sha256 {actual}, {where} records {manifest['sha256']}"
        )
    return dataset


# --------------------------------------------------------------------------------------------------- carrying


_PACK_FILE_PREFIX = "part-"
_PACK_FILE_SUFFIX = ".safetensors"


def _holds_only_pack_files(directory: Path) -> bool:
    def is_pack_file(entry: Path) -> bool:
        name = entry.name
        return entry.is_file() and (
            name == PACK_MANIFEST or (name.startswith(_PACK_FILE_PREFIX) and name.endswith(_PACK_FILE_SUFFIX))
        )

    return all(is_pack_file(entry) for entry in directory.iterdir())


def _link_or_copy(source: Path, target: Path) -> None:
    try:
        os.link(source, target)
    except OSError:  # another file system, or links not allowed
        shutil.copy2(source, target)


def spread_pack(
    pack_dir: str | os.PathLike[str],
    prefix: str,
    carry_mib: int = 48,
    *,
    carry_bytes: int | None = None,
    remote_dir: str | None = None,
) -> list[CarryDir]:
    """Spread a pack's files over carry directories ``PREFIX1``, ``PREFIX2``, ... of at most the budget each.

    Files go in pack order into the current directory while it has room, else into the next; ``pack.json`` goes
    into the first directory with room. Files are hard-linked from the pack where possible (else copied), and each
    directory is replaced atomically. A directory to be replaced must hold only pack files.

    Copying every carry directory into one directory (``remote_dir``) gives the pack back; ``read_pack`` there
    checks that all parts arrived intact.

    Args:
        pack_dir: a pack written by ``write_pack``.
        prefix: the carry directories are ``f"{prefix}{k}"`` for k = 1, 2, ...
        carry_mib: budget of each carry directory in MiB.
        carry_bytes: the budget in bytes; overrides ``carry_mib``.
        remote_dir: the directory the printed commands copy into (default ``/tmp/packs/<pack directory name>``).

    Returns:
        the carry directories, with the shell command that copies each into ``remote_dir``.

    Raises:
        PackError: a file of the pack is larger than the budget, or its size differs from ``pack.json``.
        FileExistsError: a carry directory exists and holds other files than a pack's.
    """
    summary = describe_pack(pack_dir)
    pack_dir = summary.directory
    budget = int(carry_bytes) if carry_bytes is not None else int(carry_mib) * MIB
    files = [(part.name, part.size) for part in summary.parts] + [(PACK_MANIFEST, summary.manifest_size)]
    for name, size in files:
        path = pack_dir / name
        if not path.is_file():
            raise PackMissingFileError(f"{path} is missing; rewrite the pack")
        if path.stat().st_size != size:
            raise PackCorruptError(f"{path} has {path.stat().st_size} bytes, {PACK_MANIFEST} records {size}")
        if size > budget:
            raise PackError(
                f"{path} has {size} bytes, more than the carry budget of {budget} bytes; write the pack with "
                "smaller parts (--part-mib)"
            )
    bins: list[list[tuple[str, int]]] = []
    for name, size in files:
        if name == PACK_MANIFEST:
            target = next((b for b in bins if sum(s for _, s in b) + size <= budget), None)
        else:
            target = bins[-1] if bins and sum(s for _, s in bins[-1]) + size <= budget else None
        if target is None:
            target = []
            bins.append(target)
        target.append((name, size))

    remote = remote_dir or f"/tmp/packs/{pack_dir.resolve().name}"
    carried: list[CarryDir] = []
    for index, members in enumerate(bins, start=1):
        path = Path(f"{prefix}{index}")
        if path.exists() and (not path.is_dir() or not _holds_only_pack_files(path)):
            raise FileExistsError(f"{path} exists and holds other files than a dataset pack's; refusing to replace it")
        names = tuple(name for name, _ in members)

        def fill(staging: Path, names: tuple[str, ...] = names) -> None:
            staging.chmod(_DIR_MODE)
            for name in names:
                _link_or_copy(pack_dir / name, staging / name)

        replace_directory(path, fill)
        command = f"mkdir -p {shlex.quote(remote)} && cp {shlex.quote(str(path))}/* {shlex.quote(remote)}/"
        carried.append(CarryDir(path, names, sum(size for _, size in members), command))
    return carried
