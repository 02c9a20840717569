"""Dataset manifests: what a generated dataset is, how it is made, and what its generation produced.

One JSON file per dataset, ``datasets/<family>/<name>.json`` at the top of the repository (for example
``datasets/adroit/door-expert-v0.json`` for ``yoeo-gen/door/expert-v0``). The recipe part (id, env,
recipe and parameters, behaviour policy, seed, target size, reference scores) is written by hand; the
``generated`` part is filled in by :func:`yoeo_policies.generation.generate_dataset` after a full-size run.

Where manifests are read from (:func:`manifests_dir`):

1. ``$YOEO_DATASETS_DIR`` when set;
2. the repository's ``datasets/`` when the package runs from a source checkout (editable installs too);
3. ``yoeo_policies/generation/manifests/``, the copy a wheel ships as package data. In the repository that
   path is a symbolic link to ``datasets/``, so there is one set of files and the wheel build copies them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

from .._io import atomic_write_json
from ..config import merge_overrides

__all__ = [
    "DATASETS_DIR_ENV",
    "DATASET_NAMESPACE",
    "BehaviourPolicy",
    "DatasetManifest",
    "GenerationRecord",
    "ManifestError",
    "TinyVariant",
    "UnknownDatasetError",
    "find_manifest",
    "iter_manifests",
    "load_manifest",
    "manifests_dir",
    "regenerate_command",
    "save_manifest",
]

DATASETS_DIR_ENV = "YOEO_DATASETS_DIR"
"""Environment variable naming the manifest directory (overrides the repository's ``datasets/``)."""

DATASET_NAMESPACE = "yoeo-gen"
"""First part of every generated dataset id: it says the data were made by this project, not downloaded."""

FORMAT_VERSION = 1

_ID_PATTERN = re.compile(
    rf"^{DATASET_NAMESPACE}/(?P<task>[a-z0-9]+)/(?P<kind>[a-z0-9]+(?:-[a-z0-9]+)*)-v(?P<version>\d+)$"
)


class ManifestError(ValueError):
    """A manifest file is malformed (missing or unknown keys, bad values)."""


class UnknownDatasetError(ValueError):
    """A dataset id that no manifest describes."""


@dataclass(frozen=True)
class BehaviourPolicy:
    """Who chose the actions in the data.

    Attributes:
        description: what the policy is and how actions were drawn from it.
        source: where the policy (or the demonstrations) come from: file names and their origin.
    """

    description: str
    source: str


@dataclass(frozen=True)
class TinyVariant:
    """The small version of a recipe that tests and smoke runs use.

    Attributes:
        transitions: dataset size of the tiny run.
        params: recipe parameters that replace the manifest's in the tiny run, nested objects merged key by
            key (for example fewer behaviour-cloning steps).
    """

    transitions: int
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class GenerationRecord:
    """What one generation run produced; written into the manifest and into the Minari metadata.

    Attributes:
        minari_id: the local Minari id the data were written under.
        transitions_requested: the size the recipe was asked for.
        seed: the seed the recipe ran with.
        episodes: number of episodes (the last one may be unfinished).
        transitions: number of transitions.
        terminated_episodes / truncated_episodes / unfinished_episodes: how episodes ended; unfinished
            ones were cut by the dataset size and are neither terminal nor truncated.
        mean_return / return_std: over finished episodes (all episodes when none finished).
        normalised_score: ``100 * (mean_return - ref_min) / (ref_max - ref_min)`` with the manifest's
            reference (returns of the first ``episode_steps`` steps when the reference sets them).
        sha256: :meth:`EpisodeDataset.sha256` of the data; loads are checked against it.
        generation_time_s: seconds the recipe took (data in memory); write_time_s: writing and re-reading.
        generated_at: UTC time the run finished, ISO 8601.
        device: the torch device passed to the recipe.
        machine: platform, processor and core count (and GPU when one was used).
        versions: versions of the packages the data depend on.
        recipe_stats: what the recipe reports about its run (behaviour-policy returns, replay
            deviations, source-file checksums, ...).
    """

    minari_id: str
    transitions_requested: int
    seed: int
    episodes: int
    transitions: int
    terminated_episodes: int
    truncated_episodes: int
    unfinished_episodes: int
    mean_return: float
    return_std: float
    normalised_score: float | None
    sha256: str
    generation_time_s: float
    write_time_s: float
    generated_at: str
    device: str
    machine: dict[str, Any]
    versions: dict[str, str]
    recipe_stats: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "generation record") -> "GenerationRecord":
        """Inverse of :meth:`to_dict`; unknown or missing keys raise :class:`ManifestError`."""
        return cls(**_checked_fields(cls, data, where))


@dataclass
class DatasetManifest:
    """One generated dataset: its identity, its recipe and, once made, what generation produced.

    Attributes:
        dataset_id: ``yoeo-gen/<task>/<kind>-v<N>``; also the local Minari id of the full-size data.
        family: manifest sub-directory (``adroit``, ``locomotion``, ``kitchen``).
        env_id: Gymnasium id of the environment the data come from.
        recipe: registry name of the generator (see :mod:`yoeo_policies.generation.recipes`).
        description: one paragraph on what the data are and how they follow D4RL.
        behaviour_policy: who acted.
        seed: default seed of the run.
        target_transitions: default dataset size (``None`` for unavailable datasets).
        exact_size: the recipe returns exactly the size asked for; False where the recipe decides the size
            (D4RL's medium-replay is the replay buffer up to the medium policy), the size then being a cap.
        params: recipe parameters (episode length, policy file, training settings, ...).
        parts: ids of the generated datasets this one concatenates, in order (medium-expert: its medium and
            expert), for :func:`~yoeo_policies.generation.assemble_generated`; empty for the others.
        tiny: the small variant for tests and smoke runs.
        reference: reference returns for the normalised score (``evaluation.reference``), as
            ``{"name", "min_return", "max_return", "source", "episode_steps", "note"}``.
        available: False when the recipe cannot run in this project (no source data); then
            ``unavailable_reason`` says why and generation refuses.
        unavailable_reason: the reason, shown by ``yoeo datasets list``.
        generated: the record of the last full-size generation, ``None`` before.
        format_version: manifest format version.
        path: the file the manifest was read from (not stored in the file).
    """

    dataset_id: str
    family: str
    env_id: str
    recipe: str
    description: str
    behaviour_policy: BehaviourPolicy
    seed: int = 0
    target_transitions: int | None = None
    exact_size: bool = True
    params: dict[str, Any] = field(default_factory=dict)
    parts: list[str] = field(default_factory=list)
    tiny: TinyVariant | None = None
    reference: dict[str, Any] | None = None
    available: bool = True
    unavailable_reason: str = ""
    generated: GenerationRecord | None = None
    format_version: int = FORMAT_VERSION
    path: Path | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        match = _ID_PATTERN.match(self.dataset_id)
        if match is None:
            raise ManifestError(
                f"dataset id {self.dataset_id!r} must look like '{DATASET_NAMESPACE}/<task>/<kind>-v<N>' "
                f"(lower case), e.g. '{DATASET_NAMESPACE}/door/expert-v0'"
            )
        if self.available:
            if self.target_transitions is None or self.target_transitions < 1:
                raise ManifestError(f"{self.dataset_id}: an available dataset needs target_transitions >= 1")
        elif not self.unavailable_reason:
            raise ManifestError(f"{self.dataset_id}: an unavailable dataset must say why (unavailable_reason)")
        bad_parts = [part for part in self.parts if not isinstance(part, str) or _ID_PATTERN.match(part) is None]
        if not isinstance(self.parts, list) or bad_parts:
            raise ManifestError(f"{self.dataset_id}: parts must be a list of generated dataset ids "
                                f"('{DATASET_NAMESPACE}/<task>/<kind>-v<N>'), got {self.parts!r}")
        if self.tiny is not None and self.tiny.transitions < 1:
            raise ManifestError(f"{self.dataset_id}: tiny.transitions must be >= 1")
        if self.format_version != FORMAT_VERSION:
            raise ManifestError(
                f"{self.dataset_id}: manifest format {self.format_version} is not {FORMAT_VERSION}, the one this "
                "version of yoeo-policies reads"
            )

    # ---- identity -------------------------------------------------------------------------------

    @property
    def task(self) -> str:
        """The task part of the id (``door``)."""
        return _ID_PATTERN.match(self.dataset_id)["task"]  # type: ignore[index]

    @property
    def kind(self) -> str:
        """The dataset kind (``expert``, ``medium-replay``, ...)."""
        return _ID_PATTERN.match(self.dataset_id)["kind"]  # type: ignore[index]

    @property
    def version(self) -> int:
        """The ``-vN`` number."""
        return int(_ID_PATTERN.match(self.dataset_id)["version"])  # type: ignore[index]

    @property
    def name(self) -> str:
        """File stem of the manifest: ``door-expert-v0``."""
        return f"{self.task}-{self.kind}-v{self.version}"

    def variant_id(self, transitions: int) -> str:
        """Minari id for a run of another size than the target: ``yoeo-gen/door/expert-n5000-v0``.

        Data of another size never take the dataset's own id, so ``yoeo-gen/door/expert-v0`` is always the
        full-size dataset its manifest describes.
        """
        if transitions == self.target_transitions:
            return self.dataset_id
        return f"{DATASET_NAMESPACE}/{self.task}/{self.kind}-n{int(transitions)}-v{self.version}"

    def tiny_manifest(self) -> "DatasetManifest":
        """The tiny variant as a manifest of its own (id ``...-tiny-vN``, no file, nothing generated).

        Raises:
            ManifestError: the manifest has no tiny variant.
        """
        if self.tiny is None:
            raise ManifestError(f"{self.dataset_id} defines no tiny variant")
        return dataclasses.replace(
            self,
            dataset_id=f"{DATASET_NAMESPACE}/{self.task}/{self.kind}-tiny-v{self.version}",
            target_transitions=self.tiny.transitions,
            params=merge_overrides(self.params, self.tiny.params),
            tiny=None,
            generated=None,
            path=None,
        )

    def reference_score(self) -> Any:
        """The reference as an :class:`evaluation.reference.ReferenceScore` (``None`` without one)."""
        if self.reference is None:
            return None
        from evaluation.reference import ReferenceScore

        return ReferenceScore(**self.reference)

    # ---- (de)serialisation ------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (``path`` is not stored)."""
        data = dataclasses.asdict(self)
        data.pop("path")
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], path: Path | None = None) -> "DatasetManifest":
        """Inverse of :meth:`to_dict`.

        Raises:
            ManifestError: missing or unknown keys, or invalid values (the message names ``path``).
        """
        where = str(path) if path is not None else "manifest"
        fields = _checked_fields(cls, data, where, skip=("path",))
        try:
            fields["behaviour_policy"] = BehaviourPolicy(
                **_checked_fields(BehaviourPolicy, fields["behaviour_policy"], f"{where}: behaviour_policy")
            )
            if fields.get("tiny") is not None:
                fields["tiny"] = TinyVariant(**_checked_fields(TinyVariant, fields["tiny"], f"{where}: tiny"))
            if fields.get("generated") is not None:
                fields["generated"] = GenerationRecord.from_dict(fields["generated"], f"{where}: generated")
            return cls(**fields, path=path)
        except ManifestError as exc:
            raise ManifestError(f"{where}: {exc}") from exc
        except TypeError as exc:
            raise ManifestError(f"{where}: {exc}") from exc


_VARIANT = re.compile(rf"^(?P<base>{DATASET_NAMESPACE}/[a-z0-9]+/[a-z0-9]+(?:-[a-z0-9]+)*?)"
                      r"(?:-(?P<tiny>tiny)|-n(?P<size>\d+))?-v(?P<version>\d+)$")


def regenerate_command(dataset_id: str) -> str | None:
    """The ``yoeo datasets generate`` command that makes a generated dataset again, or ``None`` for an id that is
    not a generated one: ``yoeo-gen/door/human-v0`` -> ``yoeo datasets generate yoeo-gen/door/human-v0``; the
    tiny and size variants (``...-tiny-v0``, ``...-n5000-v0``) add ``--tiny`` / ``--size 5000`` to their
    manifest's id."""
    match = _VARIANT.match(str(dataset_id))
    if match is None:
        return None
    base = f"{match['base']}-v{match['version']}"
    if match["tiny"]:
        return f"yoeo datasets generate {base} --tiny"
    if match["size"]:
        return f"yoeo datasets generate {base} --size {int(match['size'])}"
    return f"yoeo datasets generate {base}"


def _checked_fields(cls: type, data: Any, where: str, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    if not isinstance(data, Mapping):
        raise ManifestError(f"{where}: expected a JSON object, got {type(data).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls) if f.name not in skip}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ManifestError(f"{where}: unknown key(s) {unknown}; known keys: {sorted(known)}")
    required = [
        name for name, f in known.items()
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING  # type: ignore[misc]
    ]
    missing = [name for name in required if name not in data]
    if missing:
        raise ManifestError(f"{where}: missing key(s) {missing}")
    return dict(data)


# --------------------------------------------------------------------------------------------------- files


def _repo_datasets_dir() -> Path | None:
    repo = Path(__file__).resolve().parents[2]
    candidate = repo / "datasets"
    if (repo / "pyproject.toml").is_file() and candidate.is_dir():
        return candidate
    return None


def manifests_dir() -> Path:
    """The directory manifests are read from and written to (see the module docstring for the order).

    Raises:
        FileNotFoundError: ``$YOEO_DATASETS_DIR`` names a missing directory, or no manifest directory exists.
    """
    override = os.environ.get(DATASETS_DIR_ENV)
    if override:
        path = Path(override).expanduser()
        if not path.is_dir():
            raise FileNotFoundError(f"{DATASETS_DIR_ENV}={override} is not a directory")
        return path
    repo = _repo_datasets_dir()
    if repo is not None:
        return repo
    packaged = Path(__file__).resolve().parent / "manifests"
    if packaged.is_dir():
        return packaged
    raise FileNotFoundError(
        "no dataset manifests found: not in a source checkout (no datasets/ next to pyproject.toml) and the "
        f"installed package has no yoeo_policies/generation/manifests/; set {DATASETS_DIR_ENV} to a directory "
        "holding <family>/<name>.json manifests"
    )


def manifest_path(manifest: DatasetManifest, directory: Path | None = None) -> Path:
    """Where ``manifest`` lives: ``<directory>/<family>/<name>.json``."""
    return Path(directory or manifests_dir()) / manifest.family / f"{manifest.name}.json"


def load_manifest(path: str | os.PathLike[str]) -> DatasetManifest:
    """Read one manifest file.

    Raises:
        FileNotFoundError: no file at ``path``.
        ManifestError: not valid JSON, malformed, or its file name/family do not match its id.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{path} is not valid JSON: {exc}") from exc
    manifest = DatasetManifest.from_dict(data, path=path)
    if path.stem != manifest.name or path.parent.name != manifest.family:
        raise ManifestError(
            f"{path} describes {manifest.dataset_id} (family {manifest.family!r}); it must be stored as "
            f"{manifest.family}/{manifest.name}.json"
        )
    return manifest


def save_manifest(manifest: DatasetManifest, path: str | os.PathLike[str] | None = None) -> Path:
    """Write ``manifest`` atomically (readers see the old file or the whole new one) and return the path.

    ``path`` defaults to ``manifest.path``, then to :func:`manifest_path`.
    """
    target = Path(path) if path is not None else (manifest.path or manifest_path(manifest))
    atomic_write_json(target, manifest.to_dict())
    manifest.path = target
    return target


def iter_manifests(directory: str | os.PathLike[str] | None = None) -> Iterator[DatasetManifest]:
    """Every manifest under ``directory`` (default :func:`manifests_dir`), sorted by family and name."""
    root = Path(directory) if directory is not None else manifests_dir()
    for path in sorted(root.glob("*/*.json")):
        yield load_manifest(path)


def find_manifest(dataset_id: str, directory: str | os.PathLike[str] | None = None) -> DatasetManifest:
    """The manifest of ``dataset_id`` (or of its ``-tiny`` variant, returned as the tiny manifest).

    Raises:
        UnknownDatasetError: no manifest has this id; the message lists the known ids.
    """
    manifests = list(iter_manifests(directory))
    for manifest in manifests:
        if manifest.dataset_id == dataset_id:
            return manifest
        if manifest.tiny is not None and manifest.tiny_manifest().dataset_id == dataset_id:
            return manifest.tiny_manifest()
    known = ", ".join(m.dataset_id for m in manifests) or "(none)"
    where = directory if directory is not None else manifests_dir()
    raise UnknownDatasetError(f"unknown dataset {dataset_id!r}; known datasets (in {where}): {known}")
