"""A local registry of published checkpoints: ``ROOT/org/name/REVISION/`` plus a ``latest`` pointer.

Layout of one policy::

    ROOT/org/name/
        latest              the newest revision's name (replaced atomically)
        r1/                 one published revision, never modified once renamed into place
            config.json         the checkpoint (see yoeo_policies.checkpoint)
            model.safetensors
            eval_results.json   only when evaluation results are attached
            README.md           model card (YAML front matter with a Hugging Face model-index)
            manifest.json       id, revision, publication date and sequence number, policy kind, contents
                                (slim or full, networks held and left out), sha256 and size of every other file
        .lock               serialises publishers of this policy

A revision directory is a checkpoint directory that is also a Hugging Face repository snapshot: the same folder
loads with ``ActorPolicy.from_pretrained`` and uploads with ``HfApi.upload_folder``.

``publish`` stages the revision in a hidden temporary directory next to its final place, verifies every file
against the source checkpoint's checksums and the manifest, then renames it into place: readers see nothing or
the complete revision. ``resolve`` verifies the manifest before handing out a path.

``publish(..., slim=True)`` publishes a slim copy (:func:`yoeo_policies.checkpoint.slim_checkpoint`): YOEO's ``q``
and ``actor`` without the value ensemble and without optimiser state, about a fifth of the full checkpoint; the
manifest's ``contents`` and the model card say what it lacks and where the full checkpoint was.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator, Mapping, Sequence

from .._io import atomic_write_json, atomic_write_text, fsync_dir, sha256_file
from ..bc import load_bc_checkpoint
from ..checkpoint import (
    CONFIG_FILE,
    SLIM_MODULES,
    CheckpointError,
    check_storage_dtype,
    checkpoint_algorithm,
    checkpoint_contents,
    checkpoint_modules,
    load_checkpoint,
    read_config,
    slim_checkpoint,
)
from ..checkpoint import storage_dtype as checkpoint_storage_dtype  # (publish's own argument has the plain name)
from ..config import is_count
from .errors import (
    PolicyNotFoundError,
    ReadOnlyRegistryError,
    RegistryIntegrityError,
    RevisionExistsError,
)
from .ids import LATEST, PolicyId, check_revision, parse_policy_id
from .model_card import (
    EVAL_RESULTS_FILE,
    MODEL_CARD_FILE,
    eval_results_payload,
    render_model_card,
    results_summary,
    utc_now,
)

if TYPE_CHECKING:
    from evaluation.results import EvaluationResult

MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = "yoeo-policies-registry-entry"
MANIFEST_VERSION = 1
LATEST_FILE = "latest"
#: The policies (and the critic) each checkpoint algorithm gives; the first is its default.
ALGORITHM_KINDS: dict[str, tuple[str, ...]] = {"yoeo": ("actor", "nonparametric", "critic"), "bc": ("bc",)}
POLICY_KINDS = tuple(kind for kinds in ALGORITHM_KINDS.values() for kind in kinds)
_AUTO_REVISION = re.compile(r"r([1-9][0-9]*)")


def default_registry_dir() -> Path:
    """The user's registry: ``$YOEO_REGISTRY_DIR``, else ``$XDG_CACHE_HOME/yoeo-policies/registry``, else
    ``~/.cache/yoeo-policies/registry``."""
    override = os.environ.get("YOEO_REGISTRY_DIR")
    if override:
        return Path(override).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME")
    base = Path(cache).expanduser() if cache and Path(cache).expanduser().is_absolute() else Path.home() / ".cache"
    return base / "yoeo-policies" / "registry"


def shipped_registry_dir() -> Path:
    """The read-only registry inside the package (``yoeo_policies/pretrained/``)."""
    return Path(__file__).resolve().parent.parent / "pretrained"


def checkpoint_dir_of(directory: str | os.PathLike[str]) -> Path:
    """The checkpoint directory of a training output directory (its ``checkpoint/``) or of a checkpoint."""
    directory = Path(directory)
    return directory / "checkpoint" if (directory / "checkpoint").is_dir() else directory


@dataclass(frozen=True)
class RegistryEntry:
    """One published revision, as read from its manifest and ``eval_results.json`` (not yet verified unless it
    came from :meth:`Registry.resolve`).

    Attributes:
        id: the policy id with this revision (``org/name@r2``).
        revision: the revision's name.
        path: the revision's directory; it is the checkpoint directory.
        task: Gymnasium id it was evaluated on (else the checkpoint's environment).
        dataset: id of the training dataset, if recorded.
        policy_kind: ``"actor"``, ``"nonparametric"`` or ``"critic"`` when the publisher said which; ``None``
            otherwise (the checkpoint holds all networks); ``"bc"`` for a behaviour-cloning baseline.
        score_mean / score_std / score_sem: D4RL normalised score over the evaluation's episodes.
        mean_return: mean episode return.
        episodes: number of evaluation episodes.
        date: the evaluation date when results are attached, else the publication date (ISO 8601, UTC).
        published: when this revision was published.
        model_card: the ``README.md``.
        eval_results: the ``eval_results.json``, or ``None``.
        latest: this is the revision the ``latest`` pointer names.
        derived_from: for revisions made by ``attach_results``, the revision whose checkpoint they copy.
        registry: the registry's root.
        slim: the checkpoint holds only what its policies need (no value ensemble, no optimiser state); ``None``
            for manifests written before the registry recorded contents.
        contents: the manifest's ``contents`` (see :class:`~yoeo_policies.checkpoint.CheckpointContents`), or
            ``None``.
    """

    id: PolicyId
    revision: str
    path: Path
    task: str | None
    dataset: str | None
    policy_kind: str | None
    score_mean: float | None
    score_std: float | None
    score_sem: float | None
    mean_return: float | None
    episodes: int | None
    date: str | None
    published: str
    model_card: Path
    eval_results: Path | None
    latest: bool = False
    derived_from: str | None = None
    registry: Path | None = field(default=None, compare=False)
    slim: bool | None = None
    contents: dict[str, Any] | None = field(default=None, compare=False)

    def read_eval_results(self) -> dict[str, Any] | None:
        """The parsed ``eval_results.json``, or ``None`` when the revision has none."""
        if self.eval_results is None:
            return None
        return json.loads(self.eval_results.read_text(encoding="utf-8"))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (paths as strings)."""
        return {
            "id": str(self.id), "repo_id": self.id.repo_id, "revision": self.revision, "path": str(self.path),
            "task": self.task, "dataset": self.dataset, "policy_kind": self.policy_kind,
            "score_mean": self.score_mean, "score_std": self.score_std, "score_sem": self.score_sem,
            "mean_return": self.mean_return, "episodes": self.episodes, "date": self.date,
            "published": self.published, "model_card": str(self.model_card),
            "eval_results": None if self.eval_results is None else str(self.eval_results),
            "latest": self.latest, "derived_from": self.derived_from,
            "registry": None if self.registry is None else str(self.registry),
            "slim": self.slim, "contents": self.contents,
        }


# --------------------------------------------------------------------------------------------------- manifest


def _files_of(directory: Path) -> dict[str, Path]:
    """Every file (and symbolic link, which verification refuses) below ``directory`` by POSIX relative path."""
    return {path.relative_to(directory).as_posix(): path for path in sorted(directory.rglob("*"))
            if path.is_symlink() or path.is_file()}


def _file_entry(path: Path) -> dict[str, Any]:
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


def read_manifest(directory: Path) -> dict[str, Any]:
    """The checked-for-format ``manifest.json`` of a revision directory."""
    path = directory / MANIFEST_FILE
    if not path.is_file():
        raise RegistryIntegrityError(f"{directory} has no {MANIFEST_FILE}; it is not a complete registry entry")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RegistryIntegrityError(f"{path} is not valid JSON ({exc}); the entry is corrupted") from exc
    fmt = manifest.get("format") if isinstance(manifest, dict) else None
    if not isinstance(fmt, dict) or fmt.get("name") != MANIFEST_FORMAT:
        raise RegistryIntegrityError(f"{path} is not a {MANIFEST_FORMAT} manifest (format: {fmt!r})")
    if fmt.get("version") != MANIFEST_VERSION:
        raise RegistryIntegrityError(f"{path} has manifest version {fmt.get('version')!r}; this yoeo_policies "
                                     f"reads version {MANIFEST_VERSION}")
    if not isinstance(manifest.get("files"), dict) or not manifest["files"]:
        raise RegistryIntegrityError(f"{path} lists no files")
    return manifest


def verify_entry_dir(directory: Path, snapshot: bool = False) -> dict[str, Any]:
    """Check every file of a revision directory against its manifest; returns the manifest.

    Args:
        directory: a revision directory, or a Hub snapshot of one.
        snapshot: the directory is a Hugging Face snapshot: its files may be symbolic links into the Hub cache's
            blob store, and unlisted files whose first path component starts with ``.`` (``.gitattributes``)
            are tolerated. A registry revision holds plain, listed files only.

    Raises:
        RegistryIntegrityError: missing manifest, missing, unlisted, resized or altered file.
    """
    manifest = read_manifest(directory)
    listed: dict[str, Any] = manifest["files"]
    present = _files_of(directory)
    unlisted = sorted(name for name in present if name != MANIFEST_FILE and name not in listed
                      and not (snapshot and name.startswith(".")))
    if unlisted:
        raise RegistryIntegrityError(f"{directory} holds files its {MANIFEST_FILE} does not list: {unlisted[:5]}; "
                                     "the entry was altered")
    for name, entry in listed.items():
        path = present.get(name)
        if path is None or not path.is_file():
            raise RegistryIntegrityError(f"{directory / name} is missing; the entry is incomplete")
        if path.is_symlink() and not snapshot:
            raise RegistryIntegrityError(f"{path} is a symbolic link; registry entries hold plain files only")
        size = path.stat().st_size
        if size != entry.get("bytes"):
            raise RegistryIntegrityError(f"{path} has {size} bytes, {MANIFEST_FILE} records {entry.get('bytes')}: "
                                         "the file is truncated or altered")
        digest = sha256_file(path)
        if digest != entry.get("sha256"):
            raise RegistryIntegrityError(f"{path} has sha256 {digest}, {MANIFEST_FILE} records "
                                         f"{entry.get('sha256')}: the file is corrupted or altered")
    return manifest


# --------------------------------------------------------------------------------------------------- helpers


def _copy_durably(source: Path, target: Path) -> None:
    shutil.copyfile(source, target)
    with open(target, "rb+") as handle:
        os.fsync(handle.fileno())


@contextlib.contextmanager
def _exclusive(lock_path: Path) -> Iterator[bool]:
    """Hold an exclusive advisory lock on ``lock_path`` (POSIX ``flock``); yields whether a lock is held."""
    try:
        import fcntl
    except ImportError:  # not POSIX: the no-overwrite rename still holds, only auto-numbering may race
        yield False
        return
    with open(lock_path, "a+b") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield True
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _checked_kind(kind: str | None) -> str | None:
    if kind is not None and kind not in POLICY_KINDS:
        raise ValueError(f"unknown policy kind {kind!r}; choose one of {', '.join(POLICY_KINDS)}")
    return kind


def _kind_for(algorithm: str, kind: str | None, source: Path) -> str | None:
    """The policy kind to record for a checkpoint of ``algorithm``: ``kind`` if it applies, the only kind of a
    single-policy algorithm (BC) when none is given."""
    kinds = ALGORITHM_KINDS[algorithm]
    if kind is None:
        return kinds[0] if len(kinds) == 1 else None
    if kind not in kinds:
        raise ValueError(f"policy kind {kind!r} does not apply to {source}: it is a {algorithm!r} checkpoint, whose "
                         f"kinds are {', '.join(kinds)}")
    return kind


#: The YOEO network each policy kind uses.
_KIND_NEEDS = {"actor": "actor", "nonparametric": "q", "critic": "q"}


def _check_kind_fits(kind: str | None, modules: Sequence[str], source: Path, slim: bool) -> None:
    """Refuse to record a policy kind whose network the published checkpoint will not hold."""
    need = _KIND_NEEDS.get(kind or "")
    if need is not None and need not in modules:
        how = "the slim revision would hold" if slim else f"{source} is a slim checkpoint that holds"
        raise ValueError(f"policy kind {kind!r} needs the {'actor' if need == 'actor' else 'Q ensemble'} "
                         f"({need!r}), but {how} {', '.join(modules)} only")


def _verify_loadable(directory: Path, algorithm: str) -> None:
    """Load the checkpoint with its algorithm's loader: every tensor fits the networks config.json describes."""
    if algorithm == "bc":
        load_bc_checkpoint(directory)
    else:
        load_checkpoint(directory)


def _checkpoint_files(source: Path) -> tuple[dict[str, Any], list[str]]:
    """The source checkpoint's config and the files to copy (config.json plus every file it records), after
    checking each against the checksum config.json records."""
    config = read_config(source)
    files = config["files"]
    if not isinstance(files, Mapping):
        raise CheckpointError(f"{source / CONFIG_FILE} has a malformed 'files' entry: {files!r}")
    names = [CONFIG_FILE]
    for name, entry in files.items():
        if not isinstance(name, str) or "/" in name or "\\" in name or name.startswith("."):
            raise CheckpointError(f"{source / CONFIG_FILE} records an unexpected file name {name!r}")
        path = source / name
        if not path.is_file():
            raise CheckpointError(f"{path} is missing; the checkpoint is incomplete")
        digest = sha256_file(path)
        if not isinstance(entry, Mapping) or digest != entry.get("sha256"):
            raise CheckpointError(f"{path} has sha256 {digest}, {CONFIG_FILE} records "
                                  f"{entry.get('sha256') if isinstance(entry, Mapping) else entry!r}: "
                                  "the checkpoint is corrupted or altered; refusing to publish it")
        names.append(name)
    return config, names


# --------------------------------------------------------------------------------------------------- registry


class Registry:
    """A directory of published policies (see the module docstring for the layout).

    Args:
        root: the registry directory (created on the first publish).
        read_only: refuse every write (the shipped registry is read-only).
    """

    def __init__(self, root: str | os.PathLike[str], read_only: bool = False) -> None:
        self.root = Path(root).expanduser()
        self.read_only = bool(read_only)

    def __repr__(self) -> str:
        return f"Registry({str(self.root)!r}, read_only={self.read_only})"

    # ------------------------------------------------------------------ reading
    def _policy_dir(self, pid: PolicyId) -> Path:
        return self.root / pid.org / pid.name

    def revisions(self, policy_id: str | PolicyId) -> list[str]:
        """The published revisions of a policy, oldest first (in publication order)."""
        pid = parse_policy_id(policy_id)
        return [name for _, name in self._revisions_in_order(self._policy_dir(pid))]

    @staticmethod
    def _revisions_in_order(policy_dir: Path) -> list[tuple[int, str]]:
        """``(sequence, revision)`` pairs sorted by the publication sequence number each manifest records."""
        if not policy_dir.is_dir():
            return []
        found = []
        for child in policy_dir.iterdir():
            if child.name.startswith(".") or not child.is_dir():
                continue
            try:
                sequence = read_manifest(child).get("sequence")
            except RegistryIntegrityError:
                sequence = None
            found.append((sequence if isinstance(sequence, int) else 0, _revision_sort_key(child.name),
                          child.name))
        return [(sequence, name) for sequence, _, name in sorted(found)]

    def latest_revision(self, policy_id: str | PolicyId) -> str | None:
        """The revision the ``latest`` pointer names; the newest published one if the pointer is missing or
        names no revision (a publisher stopped between its rename and the pointer update)."""
        pid = parse_policy_id(policy_id)
        directory = self._policy_dir(pid)
        pointer = directory / LATEST_FILE
        if pointer.is_file():
            name = pointer.read_text(encoding="utf-8").strip()
            with contextlib.suppress(ValueError):
                if (directory / check_revision(name)).is_dir():
                    return name
        revisions = self.revisions(pid)
        return revisions[-1] if revisions else None

    def find(self, policy_id: str | PolicyId) -> RegistryEntry | None:
        """The entry an id names (its ``latest`` without a revision), unverified; ``None`` when absent."""
        pid = parse_policy_id(policy_id)
        revision = self.latest_revision(pid) if pid.wants_latest else pid.revision
        if revision is None or not (self._policy_dir(pid) / revision).is_dir():
            return None
        return self._entry(pid.with_revision(revision))

    def resolve(self, policy_id: str | PolicyId) -> RegistryEntry:
        """The entry an id names, after checking every file against its manifest.

        Raises:
            PolicyNotFoundError: no such policy or revision here (the message lists the revisions there are).
            RegistryIntegrityError: a file is missing, unlisted, resized or altered.
        """
        pid = parse_policy_id(policy_id)
        entry = self.find(pid)
        if entry is None:
            raise PolicyNotFoundError(self.describe_absence(pid))
        verify_entry_dir(entry.path)
        return entry

    def describe_absence(self, policy_id: str | PolicyId) -> str:
        """Why ``policy_id`` is not in this registry, for error messages."""
        pid = parse_policy_id(policy_id)
        where = f"{'read-only ' if self.read_only else ''}registry {self.root}"
        if not self.root.is_dir():
            return f"{where}: does not exist"
        revisions = self.revisions(pid)
        if not revisions:
            return f"{where}: no policy {pid.repo_id}"
        return f"{where}: {pid.repo_id} has revisions {', '.join(revisions)} but not {pid.revision!r}"

    def entries(self, latest_only: bool = False) -> list[RegistryEntry]:
        """Every published revision (or only each policy's latest), by id, then in publication order.

        Entries are read, not verified (:meth:`resolve` verifies); a revision whose manifest or results cannot
        be read is left out of the listing.
        """
        out: list[RegistryEntry] = []
        if not self.root.is_dir():
            return out
        for org in sorted(self.root.iterdir()):
            if org.name.startswith(".") or not org.is_dir():
                continue
            for name in sorted(org.iterdir()):
                if name.name.startswith(".") or not name.is_dir():
                    continue
                try:
                    pid = PolicyId(org.name, name.name)
                except ValueError:
                    continue  # not written by a registry: a name no id can spell
                revisions = self.revisions(pid)
                if latest_only:
                    latest = self.latest_revision(pid)
                    revisions = [latest] if latest else []
                for revision in revisions:
                    try:
                        out.append(self._entry(pid.with_revision(revision)))
                    except (RegistryIntegrityError, ValueError):
                        continue  # a damaged revision is reported by resolve(), not by a listing
        return out

    def _entry(self, pid: PolicyId) -> RegistryEntry:
        assert pid.revision is not None
        path = self._policy_dir(pid) / pid.revision
        manifest = read_manifest(path)
        if manifest.get("id") != pid.repo_id or manifest.get("revision") != pid.revision:
            raise RegistryIntegrityError(
                f"{path / MANIFEST_FILE} describes {manifest.get('id')}@{manifest.get('revision')}, but the entry "
                f"sits at {pid}: it was moved or altered"
            )
        results_path = path / EVAL_RESULTS_FILE
        payload = None
        if EVAL_RESULTS_FILE in manifest["files"]:
            try:
                payload = json.loads(results_path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, ValueError) as exc:
                raise RegistryIntegrityError(f"{results_path} is unreadable ({exc})") from exc
        try:
            summary = results_summary(payload)
        except (AttributeError, TypeError) as exc:
            raise RegistryIntegrityError(f"{results_path} does not have the eval results layout ({exc})") from exc
        published = str(manifest.get("published", ""))
        contents = manifest.get("contents") if isinstance(manifest.get("contents"), dict) else None
        return RegistryEntry(
            id=pid,
            revision=pid.revision,
            path=path,
            task=summary["task"] or manifest.get("env_id"),
            dataset=manifest.get("dataset"),
            policy_kind=manifest.get("policy_kind"),
            score_mean=summary["score_mean"],
            score_std=summary["score_std"],
            score_sem=summary["score_sem"],
            mean_return=summary["mean_return"],
            episodes=summary["episodes"],
            date=summary["date"] or published,
            published=published,
            model_card=path / MODEL_CARD_FILE,
            eval_results=results_path if payload is not None else None,
            latest=self.latest_revision(pid) == pid.revision,
            derived_from=manifest.get("derived_from"),
            registry=self.root,
            slim=contents.get("slim") if contents is not None else None,
            contents=contents,
        )

    # ------------------------------------------------------------------ writing
    def _writable(self, what: str) -> None:
        if self.read_only:
            raise ReadOnlyRegistryError(f"cannot {what}: registry {self.root} is read-only")

    def publish(
        self,
        checkpoint_dir: str | os.PathLike[str],
        policy_id: str | PolicyId,
        eval_results: "Mapping[str, Any] | EvaluationResult | None" = None,
        revision: str | None = None,
        *,
        policy_kind: str | None = None,
        derived_from: str | None = None,
        slim: bool = False,
        modules: Sequence[str] | None = None,
        storage_dtype: str = "float32",
        card_notes: Sequence[str] = (),
        source_label: str | None = None,
    ) -> RegistryEntry:
        """Publish a checkpoint as a new revision, atomically.

        Args:
            checkpoint_dir: a checkpoint directory, or a training output directory holding ``checkpoint/``.
            policy_id: ``org/name`` (a revision in the id is used when ``revision`` is not given).
            eval_results: an ``EvaluationResult`` or its ``to_dict()`` form, written as ``eval_results.json``
                and summarised in the model card; its task must be the checkpoint's environment.
            revision: the new revision's name; default the next ``rN``.
            policy_kind: which policy the results (and ``load_policy(kind="auto")``) use: ``"actor"``,
                ``"nonparametric"`` or ``"critic"`` for a YOEO checkpoint; a behaviour-cloning checkpoint is
                always ``"bc"`` (the default for it).
            derived_from: id of the revision whose checkpoint this copies (set by :meth:`attach_results`).
            slim: publish only what the policies need (:func:`~yoeo_policies.checkpoint.slim_checkpoint`): for
                YOEO the ``q`` and ``actor`` networks (``value``, ``value_target`` and optimiser state left out,
                tensors bit for bit), for BC the network without optimiser state. A checkpoint that holds no more
                than that already (every BC checkpoint without optimiser state) is published unchanged. The
                shipped registry holds slim revisions.
            modules: with ``slim``, for YOEO: the networks to keep, a non-empty subset of ``("q", "actor")``
                (``["actor"]`` for an actor-only revision).
            storage_dtype: with ``slim``: ``"float16"`` stores the tensors in half precision (half the size, loaded
                as float32; see :func:`~yoeo_policies.checkpoint.slim_checkpoint`). ``eval_results`` must then be
                scores of the float16 weights (``yoeo publish --evaluate`` scores the copy it publishes).
            card_notes: Markdown lines the model card shows after its evaluation section (e.g. results of other
                seeds); a revision made later by :meth:`attach_results` does not carry them.
            source_label: with ``slim``, how the revision's ``full_checkpoint`` record names the source checkpoint
                (default its path, home as ``~``); a slim source keeps the name it records.

        Returns:
            the new, verified entry; the ``latest`` pointer names it.

        Raises:
            RevisionExistsError: the revision is already published (it is never overwritten).
            ReadOnlyRegistryError: this registry is read-only.
            InvalidPolicyIdError: unsafe or malformed id or revision (also ``"latest"``, which is reserved).
            CheckpointError: the source is not a complete, intact checkpoint.
            InvalidEvalResultsError: malformed results, or results for another task.
            ValueError: a policy kind of another algorithm than the checkpoint's, or one whose network the
                revision would not hold; ``modules`` without ``slim`` or for a BC checkpoint.
        """
        self._writable(f"publish {policy_id}")
        pid = parse_policy_id(policy_id)
        if revision is not None and pid.revision is not None and revision != pid.revision:
            raise ValueError(f"policy id {pid} names revision {pid.revision!r} but revision={revision!r} was given")
        revision = revision if revision is not None else pid.revision
        if revision is not None:
            check_revision(revision)
            if revision == LATEST:
                raise ValueError(f"{LATEST!r} names the newest revision and cannot be published as a revision")
        policy_kind = _checked_kind(policy_kind)
        source = checkpoint_dir_of(checkpoint_dir)
        config, names = _checkpoint_files(source)
        algorithm = checkpoint_algorithm(config)
        policy_kind = _kind_for(algorithm, policy_kind, source)
        if modules is not None and not slim:
            raise ValueError("modules= chooses the networks of a slim revision; pass slim=True with it")
        check_storage_dtype(storage_dtype)
        if storage_dtype != "float32" and not slim:
            raise ValueError(f"storage_dtype={storage_dtype!r} stores a slim revision in {storage_dtype}; pass "
                             "slim=True with it")
        if modules is not None and algorithm != "yoeo":
            raise ValueError(f"{source} is a behaviour-cloning checkpoint with one network; modules= applies to "
                             "YOEO checkpoints only")
        if modules is not None and (isinstance(modules, str) or not modules
                                    or not set(modules) <= set(SLIM_MODULES)):
            raise ValueError(f"modules= must be a non-empty subset of {', '.join(SLIM_MODULES)} (the networks a "
                             f"slim revision can keep), got {modules!r}")
        contents = checkpoint_contents(config, source)
        copy_as_is = True
        if algorithm == "yoeo":
            held = checkpoint_modules(config, source)
            keep = tuple(name for name in held if name in (SLIM_MODULES if modules is None else modules))
            if slim:
                lacking = sorted(set(SLIM_MODULES if modules is None else modules) - set(held))
                if lacking and modules is not None:
                    raise CheckpointError(f"{source} holds {', '.join(held)} only, not {', '.join(lacking)}")
                copy_as_is = contents.slim and keep == held
            _check_kind_fits(policy_kind, keep if slim else held, source, slim and not copy_as_is)
        elif slim:
            copy_as_is = contents.slim
        if slim:  # a slim source already in the asked storage dtype is published unchanged
            copy_as_is = copy_as_is and checkpoint_storage_dtype(config, source) == storage_dtype
        payload = None if eval_results is None else eval_results_payload(eval_results, config.get("env_id"))

        policy_dir = self._policy_dir(pid)
        policy_dir.mkdir(parents=True, exist_ok=True)
        with _exclusive(policy_dir / ".lock") as locked:
            if locked:
                _remove_stale_staging(policy_dir)
            if revision is None:
                revision = self._next_revision(policy_dir)
            final = policy_dir / revision
            if final.exists():
                raise RevisionExistsError(f"{pid.repo_id}@{revision} is already published at {final}; published "
                                          "revisions are never overwritten (publish without a revision for the "
                                          "next rN, or pick another name)")
            full_id = pid.with_revision(revision)
            staging = Path(tempfile.mkdtemp(prefix=f".{revision}.", suffix=".tmp", dir=policy_dir))
            try:
                if copy_as_is:
                    for name in names:
                        _copy_durably(source / name, staging / name)
                    _checkpoint_files(staging)
                else:
                    slim_checkpoint(source, staging, modules=keep if algorithm == "yoeo" else None,
                                    storage_dtype=storage_dtype, source_label=source_label)
                    config, _ = _checkpoint_files(staging)
                _verify_loadable(staging, algorithm)
                if payload is not None:
                    payload["policy_id"] = str(full_id)
                    payload["checkpoint_files"] = config["files"]
                    atomic_write_json(staging / EVAL_RESULTS_FILE, payload)
                atomic_write_text(staging / MODEL_CARD_FILE, render_model_card(
                    str(full_id), config, payload, policy_kind, derived_from, notes=list(card_notes)))
                dataset = config.get("dataset") or {}
                manifest = {
                    "format": {"name": MANIFEST_FORMAT, "version": MANIFEST_VERSION},
                    "id": pid.repo_id,
                    "revision": revision,
                    "published": utc_now(),
                    "sequence": max((n for n, _ in self._revisions_in_order(policy_dir)), default=0) + 1,
                    "policy_kind": policy_kind,
                    "env_id": config.get("env_id"),
                    "dataset": dataset.get("id"),
                    "derived_from": derived_from,
                    "contents": checkpoint_contents(config, staging).to_json(),
                    "files": {name: _file_entry(path) for name, path in _files_of(staging).items()},
                }
                atomic_write_json(staging / MANIFEST_FILE, manifest)
                verify_entry_dir(staging)
                fsync_dir(staging)
                try:
                    os.rename(staging, final)
                except OSError as exc:
                    if exc.errno in (errno.EEXIST, errno.ENOTEMPTY):
                        raise RevisionExistsError(f"{full_id} was published by someone else meanwhile") from exc
                    raise
            except BaseException:
                shutil.rmtree(staging, ignore_errors=True)
                raise
            atomic_write_text(policy_dir / LATEST_FILE, revision + "\n")
            fsync_dir(policy_dir)
        return self._entry(full_id)

    def attach_results(
        self,
        policy_id: str | PolicyId,
        eval_results: "Mapping[str, Any] | EvaluationResult",
        revision: str | None = None,
    ) -> RegistryEntry:
        """Publish a new revision with the checkpoint of ``policy_id`` (verified first) plus ``eval_results``.

        The revision ``policy_id`` names is left as it was; the new one records it as ``derived_from`` and keeps
        its policy kind. Pass the exact revision that was evaluated (``org/name@r3``), not ``org/name``, when
        another publisher may add revisions meanwhile.
        """
        self._writable(f"attach results to {policy_id}")
        if eval_results is None:
            raise ValueError("attach_results needs evaluation results")
        source = self.resolve(policy_id)
        return self.publish(source.path, source.id.with_revision(None), eval_results, revision=revision,
                            policy_kind=source.policy_kind, derived_from=str(source.id))

    def prune(self, policy_ids: Sequence[str | PolicyId] | None = None, keep: int = 1,
              dry_run: bool = False) -> list[str]:
        """Remove all but the ``keep`` newest revisions of each policy (of ``policy_ids``, default all).

        For a registry that ships in a package, where a superseded revision (the same checkpoint re-scored, an
        older training run) only takes space. The revision the ``latest`` pointer names is always kept, and so is
        the highest-numbered ``rN``, so that automatic revision names are never reused.
        Each revision goes under the policy's lock, renamed away first, so a reader sees it whole or not at all.

        Returns:
            the removed (with ``dry_run``: the removable) ids, ``org/name@rN``, oldest first per policy.
        Raises:
            ValueError: ``keep`` < 1.
            PolicyNotFoundError: a named policy is not here.
            RegistryError: the registry is read-only (not with ``dry_run``).
        """
        if not is_count(keep, 1):
            raise ValueError(f"keep must be an integer >= 1 (the latest revision always stays), got {keep!r}")
        if not dry_run:
            self._writable("prune revisions")
        if policy_ids is None:
            pids = sorted({entry.id.with_revision(None) for entry in self.entries()}, key=str)
        else:
            pids = [parse_policy_id(pid).with_revision(None) for pid in policy_ids]
            for pid in pids:
                if not self.revisions(pid):
                    raise PolicyNotFoundError(self.describe_absence(pid))
        removed: list[str] = []
        for pid in pids:
            policy_dir = self._policy_dir(pid)
            with _exclusive(policy_dir / ".lock") if not dry_run else contextlib.nullcontext(True):
                revisions = self.revisions(pid)
                latest = self.latest_revision(pid)
                top = _highest_auto_number(revisions)
                highest = f"r{top}" if top else None
                stale = [name for name in revisions[:-keep] if name not in (latest, highest)]
                for name in stale:
                    removed.append(str(pid.with_revision(name)))
                    if dry_run:
                        continue
                    doomed = policy_dir / f".{name}.pruned.tmp"
                    os.rename(policy_dir / name, doomed)
                    fsync_dir(policy_dir)
                    shutil.rmtree(doomed)
        return removed

    @staticmethod
    def _next_revision(policy_dir: Path) -> str:
        return f"r{_highest_auto_number(child.name for child in policy_dir.iterdir()) + 1}"


def _highest_auto_number(names: Iterable[str]) -> int:
    """The largest ``N`` of the automatic revision names ``rN`` among ``names`` (0 when there is none)."""
    return max((int(m.group(1)) for name in names if (m := _AUTO_REVISION.fullmatch(name))), default=0)


def _revision_sort_key(name: str) -> tuple[int, int, str]:
    match = _AUTO_REVISION.fullmatch(name)
    return (0, int(match.group(1)), "") if match else (1, 0, name)


def _remove_stale_staging(policy_dir: Path) -> None:
    """Delete staging directories left by publishers that died: under the lock no staging is live."""
    for child in policy_dir.iterdir():
        if child.name.startswith(".") and child.name.endswith(".tmp") and child.is_dir():
            shutil.rmtree(child, ignore_errors=True)
