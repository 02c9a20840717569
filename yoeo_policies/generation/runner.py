"""Run a recipe, store its data as a local Minari dataset, record the result in the manifest.

``generate_dataset`` is what ``yoeo datasets generate`` calls; ``load_generated`` loads a generated
dataset and checks it against the recorded checksum; ``dataset_rows`` is the ``yoeo datasets list`` table.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import os
import platform
import time
import warnings
from dataclasses import dataclass
from importlib import metadata as _metadata
from pathlib import Path
from typing import Any

import numpy as np

from ..data.adapters import IdentityAdapter
from ..data.episodes import EpisodeDataset
from ..data.sources import DatasetUnavailableError, delete_minari_dataset, load_minari, write_minari_dataset
from .manifest import DATASETS_DIR_ENV, DatasetManifest, GenerationRecord, find_manifest, iter_manifests, save_manifest
from .recipes import RecipeNotAvailableError, get_recipe

__all__ = [
    "ChecksumMismatchError",
    "GenerationResult",
    "WORK_DIR_ENV",
    "dataset_rows",
    "dataset_statistics",
    "generate_dataset",
    "assemble_generated",
    "load_generated",
    "local_minari_path",
    "machine_info",
    "package_versions",
]

WORK_DIR_ENV = "YOEO_GENERATION_WORK_DIR"
"""Root of the recipes' work directories (default ``~/.cache/yoeo-policies/generation``)."""

# Key of the Minari metadata entry (inside the ``yoeo_metadata`` dict that write_minari_dataset stores)
# holding the generation record and the manifest the data were made from.
_META_GENERATION = "generation"
_META_MANIFEST = "manifest"
_META_RECIPE = "recipe_metadata"

_VERSIONED_PACKAGES = (
    "yoeo-policies", "numpy", "torch", "mujoco", "gymnasium", "gymnasium-robotics", "minari", "h5py",
)  # fmt: skip


class ChecksumMismatchError(ValueError):
    """Local data differ from the checksum recorded when they were generated."""


@dataclass
class GenerationResult:
    """What :func:`generate_dataset` returns.

    Attributes:
        manifest: the manifest, with ``generated`` filled in for a full-size run.
        record: the generation record (also stored in the Minari metadata).
        dataset: the data as written (``load_minari(record.minari_id)`` gives the same episodes).
        manifest_written: where the updated manifest was written (only with ``record=True``; ``None`` for runs
            of another size, tiny runs and manifests without a file).
        matches_manifest: whether the data are the ones the manifest's record describes (same sha256): ``None``
            when the manifest records no generation of this id. Generation is reproducible bit for bit only
            with the same package versions and processor, so ``False`` usually means another machine, not a
            fault; the non-parametric policies trained on the recorded data then need ``verify_dataset=False``.
    """

    manifest: DatasetManifest
    record: GenerationRecord
    dataset: EpisodeDataset
    manifest_written: Path | None
    matches_manifest: bool | None = None


# --------------------------------------------------------------------------------------------------- provenance


def package_versions() -> dict[str, str]:
    """Installed versions of the packages generated data depend on (``"not installed"`` when absent)."""
    versions = {"python": platform.python_version()}
    for name in _VERSIONED_PACKAGES:
        try:
            versions[name] = _metadata.version(name)
        except _metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(device: str = "cpu") -> dict[str, Any]:
    """Platform, processor and logical core count; the GPU name when ``device`` is a CUDA device."""
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
    }
    if device.startswith("cuda"):
        import torch

        if torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


# --------------------------------------------------------------------------------------------------- statistics


def dataset_statistics(dataset: EpisodeDataset, manifest: DatasetManifest) -> dict[str, Any]:
    """Episode counts by ending, return statistics and the normalised score of the data.

    Returns and the score are over the finished (terminated or truncated) episodes, or over all episodes
    when none finished: an episode cut by the dataset size has a partial return.
    """
    terminated = sum(ep.terminal for ep in dataset)
    truncated = sum(bool(ep.truncations[-1]) and not ep.terminal for ep in dataset)
    finished = [ep for ep in dataset if ep.terminal or bool(ep.truncations[-1])] or list(dataset)
    returns = np.array([float(ep.rewards.sum()) for ep in finished])
    reference = manifest.reference_score()
    score = None
    if reference is not None:
        steps = reference.episode_steps
        scored = [float(ep.rewards[:steps].sum()) if steps else float(ep.rewards.sum()) for ep in finished]
        score = float(reference.normalise(float(np.mean(scored))))
    return {
        "episodes": len(dataset),
        "transitions": dataset.num_transitions,
        "terminated_episodes": int(terminated),
        "truncated_episodes": int(truncated),
        "unfinished_episodes": len(dataset) - int(terminated) - int(truncated),
        "mean_return": float(returns.mean()),
        "return_std": float(returns.std()),
        "normalised_score": score,
    }


# --------------------------------------------------------------------------------------------------- Minari


def local_minari_path(minari_id: str) -> Path:
    """Directory of a local Minari dataset under the Minari root (``MINARI_DATASETS_PATH``)."""
    from minari.storage.datasets_root_dir import get_dataset_path

    return Path(get_dataset_path(minari_id))


def _is_local(minari_id: str) -> bool:
    return (local_minari_path(minari_id) / "data" / "metadata.json").is_file()


def _default_work_dir(manifest: DatasetManifest) -> Path:
    root = os.environ.get(WORK_DIR_ENV)
    base = Path(root).expanduser() if root else Path.home() / ".cache" / "yoeo-policies" / "generation"
    return base / manifest.family / manifest.name


# --------------------------------------------------------------------------------------------------- generate


def generate_dataset(
    dataset: str | DatasetManifest,
    *,
    size: int | None = None,
    seed: int | None = None,
    device: str = "cpu",
    overwrite: bool = False,
    progress: bool = True,
    work_dir: str | os.PathLike[str] | None = None,
    manifests: str | os.PathLike[str] | None = None,
    record: bool = False,
    from_parts: bool | None = None,
) -> GenerationResult:
    """Generate a dataset from its manifest and store it as a local Minari dataset.

    The full-size run (``size`` left out or equal to the target) is written under the dataset's own id, a run
    of another size under :meth:`DatasetManifest.variant_id`. Every run's record is stored with the data (in
    the Minari metadata), and loads are checked against it (:func:`load_generated`). The manifest file's record, the
    reference generation, is left alone unless
    ``record=True`` (a full-size run of a manifest file; written atomically, and when its directory is not
    writable, a warning and the record stays with the data only); the result says whether the new data equal
    the manifest's record.

    Args:
        dataset: a dataset id (looked up with :func:`find_manifest`) or a manifest.
        size: transitions to generate (default ``manifest.target_transitions``).
        seed: the run's seed (default ``manifest.seed``).
        device: torch device the recipe may use.
        overwrite: replace local data with the same id.
        progress: show progress bars.
        work_dir: directory for the recipe's intermediate files (default
            ``$YOEO_GENERATION_WORK_DIR/<family>/<name>`` or ``~/.cache/yoeo-policies/generation/...``).
        manifests: manifest directory for the id lookup (default :func:`manifests_dir`).
        record: write the full-size run's record into the manifest file, replacing the one there (what a
            maintainer does to make these data the reference generation).
        from_parts: for a dataset whose manifest lists ``parts`` (medium-expert), concatenate the local
            generations of those parts, checked as :func:`assemble_generated` does, instead of running the
            recipe (which generates them again): ``None`` (default) does so when every part is stored locally,
            was made with the same seed and the run is the full-size one; ``True`` requires it; ``False`` runs the
            recipe.

    Raises:
        ValueError: ``record=True`` for a run that cannot be recorded (another size, a tiny manifest, a
            manifest without a file), or ``from_parts=True`` where the parts cannot be used (the message says
            why); checked before any work.
        UnknownDatasetError: no manifest has this id.
        RecipeNotAvailableError: the manifest is marked unavailable or its recipe cannot be imported.
        FileExistsError: the Minari id exists locally and ``overwrite`` is False (checked before any work).
        ValueError: the recipe returned data that break its contract (type, size, env id).
    """
    manifest = dataset if isinstance(dataset, DatasetManifest) else find_manifest(dataset, manifests)
    if not manifest.available:
        raise RecipeNotAvailableError(f"{manifest.dataset_id}: {manifest.unavailable_reason}")
    size = int(manifest.target_transitions if size is None else size)  # type: ignore[arg-type]
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    seed = int(manifest.seed if seed is None else seed)
    full_size = size == manifest.target_transitions
    minari_id = manifest.variant_id(size)
    if record and not (full_size and manifest.path is not None):
        raise ValueError(
            f"{minari_id}: only a full-size run of a manifest file can be recorded in the manifest (record=True, "
            "--record); this run's record is stored with the data"
        )
    if _is_local(minari_id) and not overwrite:
        raise FileExistsError(
            f"Minari dataset {minari_id!r} already exists at {local_minari_path(minari_id)}; pass overwrite=True "
            "(--overwrite) to replace it"
        )
    no_parts = _why_not_from_parts(manifest, full_size, seed)
    if from_parts is True and no_parts is not None:
        raise ValueError(f"{minari_id} cannot be assembled from its parts (from_parts=True): {no_parts}")
    assemble = from_parts is not False and no_parts is None

    start = time.perf_counter()
    if assemble:
        data = _assemble(manifest, [load_generated(part, manifests=manifests) for part in manifest.parts])
        data.metadata = {"assembled_from": data.metadata["assembled_from"],
                         "note": f"the local generations of {', '.join(manifest.parts)} concatenated (what recipe "
                                 f"{manifest.recipe} makes), instead of running it"}
    else:
        recipe = get_recipe(manifest.recipe)
        work = Path(work_dir) if work_dir is not None else _default_work_dir(manifest)
        work.mkdir(parents=True, exist_ok=True)
        data = recipe(manifest, size=size, seed=seed, device=device, progress=progress, work_dir=work)
    generation_s = time.perf_counter() - start
    _check_contract(manifest, data, size)

    stats = dataset_statistics(data, manifest)
    record_fields = dict(
        minari_id=minari_id,
        transitions_requested=size,
        seed=seed,
        **stats,
        sha256=data.sha256(),
        generation_time_s=round(generation_s, 3),
        write_time_s=0.0,
        generated_at="",
        device=device,
        machine=machine_info(device),
        versions=package_versions(),
        recipe_stats=_without_home(_json_ready(data.metadata)),
    )
    start = time.perf_counter()
    reference = manifest.reference_score()
    out = EpisodeDataset(
        data.episodes,
        env_id=manifest.env_id,
        dataset_id=minari_id,
        adapter=dict(data.adapter) if data.adapter else IdentityAdapter(data.obs_dim).to_json(),
        ref_min_score=None if reference is None else reference.min_return,
        ref_max_score=None if reference is None else reference.max_return,
        metadata={},
    )
    write_minari_dataset(
        out,
        minari_id,
        env_id=manifest.env_id,
        overwrite=overwrite,
        algorithm_name=manifest.behaviour_policy.description,
        description=f"{manifest.description} Generated by yoeo-policies (recipe {manifest.recipe}, seed {seed}).",
    )
    try:
        reloaded = load_minari(minari_id)
        if reloaded.sha256() != record_fields["sha256"]:
            raise ChecksumMismatchError(
                f"{minari_id}: the data read back from Minari differ from the generated data "
                f"({reloaded.sha256()} != {record_fields['sha256']})"
            )
        record_fields["write_time_s"] = round(time.perf_counter() - start, 3)
        record_fields["generated_at"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        run_record = GenerationRecord(**record_fields)
        manifest_json = {k: v for k, v in manifest.to_dict().items() if k != "generated"}
        _update_minari_metadata(minari_id, {
            _META_GENERATION: run_record.to_dict(), _META_MANIFEST: manifest_json,
        })
    except BaseException:
        delete_minari_dataset(minari_id)
        raise

    matches = _matches_manifest(manifest, minari_id, run_record.sha256)
    written: Path | None = None
    updated = manifest
    if record:
        updated = dataclasses.replace(manifest, generated=run_record)
        if os.access(manifest.path.parent, os.W_OK):  # type: ignore[union-attr]
            written = save_manifest(updated, manifest.path)
        else:
            warnings.warn(f"{manifest.path.parent} is not writable: the generation record of {minari_id} is stored "  # type: ignore[union-attr]
                          f"with the data only (set {DATASETS_DIR_ENV} to a writable copy of the manifests)",
                          stacklevel=2)
    out.metadata = {_META_GENERATION: run_record.to_dict(), _META_MANIFEST: manifest_json}
    return GenerationResult(manifest=updated, record=run_record, dataset=out, manifest_written=written,
                            matches_manifest=matches)


def _recorded(manifest: DatasetManifest | None, minari_id: str) -> GenerationRecord | None:
    """The manifest's generation record of ``minari_id`` (``None``: no manifest, or it records another id or none)."""
    recorded = None if manifest is None else manifest.generated
    return recorded if recorded is not None and recorded.minari_id == minari_id else None


def _matches_manifest(manifest: DatasetManifest, minari_id: str, sha256: str) -> bool | None:
    """Whether ``sha256`` is the one the manifest records for ``minari_id`` (``None``: it records none)."""
    recorded = _recorded(manifest, minari_id)
    return None if recorded is None else recorded.sha256 == sha256


def _check_contract(manifest: DatasetManifest, data: EpisodeDataset, size: int) -> None:
    if not isinstance(data, EpisodeDataset):
        raise ValueError(f"recipe {manifest.recipe!r} returned {type(data).__name__}, not an EpisodeDataset")
    exact = data.num_transitions == size if manifest.exact_size else 1 <= data.num_transitions <= size
    if not exact:
        raise ValueError(
            f"recipe {manifest.recipe!r} returned {data.num_transitions} transitions for {manifest.dataset_id}, "
            f"asked for {'exactly' if manifest.exact_size else 'at most'} {size}"
        )
    if data.env_id not in (None, manifest.env_id):
        raise ValueError(
            f"recipe {manifest.recipe!r} returned data of {data.env_id}, the manifest says {manifest.env_id}"
        )


def _update_minari_metadata(minari_id: str, entries: dict[str, Any]) -> None:
    import minari

    mds = minari.load_dataset(minari_id)
    extra = dict(mds.storage.metadata.get("yoeo_metadata") or {})
    extra.update(entries)
    mds.storage.update_metadata({"yoeo_metadata": extra})


def _without_home(value: Any) -> Any:
    """The record with this machine's home directory written as ``~``: manifests are committed and shared."""
    home = str(Path.home())
    if isinstance(value, dict):
        return {k: _without_home(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_without_home(v) for v in value]
    if isinstance(value, str) and home not in ("", "/") and (value == home or value.startswith(home + "/")):
        return "~" + value[len(home):]
    return value


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


# --------------------------------------------------------------------------------------------------- load


def _stored_record(minari_id: str) -> dict[str, Any] | None:
    import minari

    meta = minari.load_dataset(minari_id).storage.metadata
    return (meta.get("yoeo_metadata") or {}).get(_META_GENERATION)


def load_generated(
    dataset_id: str,
    *,
    verify: bool = True,
    manifests: str | os.PathLike[str] | None = None,
) -> EpisodeDataset:
    """Load a generated dataset and check its content against the sha256 recorded when it was generated.

    The check is against the record stored with the data (every run stores one), or, for data without one,
    the manifest's record. Data of another generation than the manifest's (another machine or package
    versions) load; ``metadata["matches_manifest"]`` says whether they are the manifest's reference data
    (``None``: the manifest records no generation of this id).

    ``dataset_id`` is a manifest id, a ``-tiny`` id or a size variant id.

    Raises:
        DatasetUnavailableError: the data are not stored locally (the message says how to generate them).
        ChecksumMismatchError: the content differs from the record, or there is no record to check against.
    """
    if not _is_local(dataset_id):
        raise DatasetUnavailableError(
            f"generated dataset {dataset_id!r} is not stored under this Minari root "
            f"({local_minari_path(dataset_id).parent}); make it with `yoeo datasets generate {dataset_id}`"
        )
    data = load_minari(dataset_id)
    try:
        manifest = find_manifest(dataset_id, manifests)
    except (ValueError, FileNotFoundError):
        manifest = None
    if not verify:
        return data
    regenerate = (f"regenerate with `yoeo datasets generate {dataset_id} --overwrite`, or load with "
                  "verify=False")
    stored = data.metadata.get(_META_GENERATION)
    if isinstance(stored, dict) and stored.get("sha256"):
        expected, source = str(stored["sha256"]), "the record stored with the data"
    elif (recorded := _recorded(manifest, dataset_id)) is not None:
        expected, source = recorded.sha256, f"the manifest {manifest.path}"  # type: ignore[union-attr]
    else:
        raise ChecksumMismatchError(f"{dataset_id}: no checksum recorded (neither with the data nor in a manifest); "
                                    f"{regenerate}")
    actual = data.sha256()
    if actual != expected:
        raise ChecksumMismatchError(
            f"{dataset_id}: local data have sha256 {actual}, {source} records {expected}: the data were changed "
            f"after generation; {regenerate}"
        )
    data.metadata["matches_manifest"] = None if manifest is None else _matches_manifest(manifest, dataset_id, actual)
    return data


# --------------------------------------------------------------------------------------------------- list


def dataset_rows(manifests: str | os.PathLike[str] | None = None) -> list[dict[str, Any]]:
    """One row per manifest: id, env, recipe, status, episodes, transitions, data score.

    ``generated`` is ``"local"`` when the data under this Minari root are the manifest's recorded ones (or
    it records none), ``"local, other"`` when they are another generation (other package versions or
    machine), ``"recorded"`` when the manifest has a record but the data are not here, ``"no"`` before
    generation and ``"not available"`` for recipes that cannot run here (``note`` says why). The numbers are
    those of the local data when there are any.
    """
    rows = []
    for manifest in iter_manifests(manifests):
        record = manifest.generated
        if not manifest.available:
            status = "not available"
        elif _is_local(manifest.dataset_id):
            status = "local"
            stored = _stored_record(manifest.dataset_id)
            if stored is not None:
                local = GenerationRecord.from_dict(stored)
                if record is not None and record.minari_id == local.minari_id and record.sha256 != local.sha256:
                    status = "local, other"
                record = local
        else:
            status = "recorded" if record is not None else "no"
        rows.append({
            "id": manifest.dataset_id,
            "env": manifest.env_id,
            "recipe": manifest.recipe,
            "generated": status,
            "episodes": None if record is None else record.episodes,
            "transitions": None if record is None else record.transitions,
            "target": manifest.target_transitions,
            "score": None if record is None else record.normalised_score,
            "note": manifest.unavailable_reason if not manifest.available else "",
        })
    return rows


def assemble_generated(
    dataset_id: str,
    parts: "list[EpisodeDataset] | tuple[EpisodeDataset, ...]",
    *,
    manifests: str | os.PathLike[str] | None = None,
) -> EpisodeDataset:
    """A generated dataset rebuilt from datasets whose episodes it consists of, in order: ``medium-expert``
    from its ``medium`` and ``expert`` (the recipe concatenates them), so that a machine that has those two need
    not be sent the 2M-transition dataset as well.

    The concatenation is accepted when it has the sha256 the manifest records, or when the parts are, in
    order, generations of the datasets the manifest lists as its ``parts``, each with the sha256 recorded with
    it (loaded by :func:`load_generated` or from a pack of it): another generation of the dataset, for data
    regenerated on another machine. ``metadata["matches_manifest"]`` says which.

    Raises:
        ManifestError / UnknownDatasetError: no manifest for ``dataset_id``.
        ChecksumMismatchError: the concatenation is neither the recorded dataset nor an assembly of its listed
            parts (wrong parts, wrong order, other data); nothing is returned.
        ValueError: no parts, or parts of another env or observation adapter.
    """
    if not parts:
        raise ValueError(f"{dataset_id}: give the datasets it is made of, in order")
    return _assemble(find_manifest(dataset_id, manifests), parts)


def _assemble(manifest: DatasetManifest, parts: "list[EpisodeDataset] | tuple[EpisodeDataset, ...]") -> EpisodeDataset:
    dataset_id = manifest.dataset_id
    record = _recorded(manifest, dataset_id)
    for part in parts:
        if part.env_id != manifest.env_id:
            raise ValueError(f"{dataset_id} is {manifest.env_id} data; part {part.dataset_id!r} is {part.env_id}")
        if part.adapter != parts[0].adapter:
            raise ValueError(f"{dataset_id}: parts {parts[0].dataset_id!r} and {part.dataset_id!r} have different "
                             "observation adapters")
    episodes = [episode for part in parts for episode in part.episodes]
    part_records = [{"dataset_id": part.dataset_id, "sha256": part.sha256(), "transitions": part.num_transitions,
                     "generated_at": (part.metadata.get(_META_GENERATION) or {}).get("generated_at")}
                    for part in parts]
    assembled = EpisodeDataset(
        episodes, env_id=manifest.env_id, dataset_id=dataset_id, adapter=parts[0].adapter,
        ref_min_score=parts[0].ref_min_score, ref_max_score=parts[0].ref_max_score,
        metadata={_META_MANIFEST: manifest.to_dict(), "assembled_from": part_records})
    actual = assembled.sha256()
    if record is not None and actual == record.sha256:
        assembled.metadata.update({_META_GENERATION: record.to_dict(), "matches_manifest": True})
        return assembled
    problem = _unlisted_parts(manifest, parts, part_records)
    if problem is None:
        assembled.metadata["matches_manifest"] = None if record is None else False
        return assembled
    names = " + ".join(repr(part.dataset_id) for part in parts)
    recorded = "its manifest records no generation of this id" if record is None else \
        f"the manifest records {record.sha256} ({record.transitions} transitions)"
    raise ChecksumMismatchError(
        f"{dataset_id}: {names} concatenated in this order have sha256 {actual} ({assembled.num_transitions} "
        f"transitions), but {recorded}, and {problem}; these are not the parts it is made of")


def _unlisted_parts(manifest: DatasetManifest, parts: "list[EpisodeDataset] | tuple[EpisodeDataset, ...]",
                    part_records: list[dict[str, Any]]) -> str | None:
    """Why ``parts`` are not an assembly of another generation of the manifest's listed parts (``None``: they are)."""
    if not manifest.parts:
        return "the manifest lists no parts to assemble it from"
    ids = [part.dataset_id for part in parts]
    if ids != manifest.parts:
        return f"the manifest lists its parts as {manifest.parts}, in this order"
    for part, summary in zip(parts, part_records):
        stored = (part.metadata.get(_META_GENERATION) or {}).get("sha256")
        if stored != summary["sha256"]:
            return (f"{part.dataset_id!r} is not a checked generation (sha256 {summary['sha256']}, its generation "
                    f"record says {stored})")
    total = sum(summary["transitions"] for summary in part_records)
    if manifest.exact_size and total != manifest.target_transitions:
        return f"the parts have {total} transitions in all, the manifest's target is {manifest.target_transitions}"
    return None


def _why_not_from_parts(manifest: DatasetManifest, full_size: bool, seed: int) -> str | None:
    """Why :func:`generate_dataset` cannot concatenate the manifest's local parts instead of running the recipe
    (``None``: it can)."""
    if not manifest.parts:
        return f"its manifest lists no parts (recipe {manifest.recipe})"
    if not full_size or manifest.path is None:
        return "only the full-size dataset of a manifest file is made of its parts"
    for part in manifest.parts:
        if not _is_local(part):
            return f"part {part} is not stored locally (`yoeo datasets generate {part}` makes it)"
        stored = _stored_record(part)
        if stored is None or stored.get("seed") != seed:
            made = "with no generation record" if stored is None else f"with seed {stored.get('seed')}"
            return f"the local {part} was made {made}, this run uses seed {seed}"
    return None
