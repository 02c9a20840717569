"""``load_policy(id_or_path)``: a local directory, then the user registry, then the shipped one, then (only when
enabled) the Hugging Face Hub."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..checkpoint import checkpoint_algorithm, checkpoint_modules, read_config
from .errors import InvalidPolicyIdError, PolicyNotFoundError
from .hub import HUB_ENV, download_snapshot, hub_allowed
from .ids import PolicyId, parse_policy_id
from .store import (
    ALGORITHM_KINDS,
    MANIFEST_FILE,
    POLICY_KINDS,
    Registry,
    RegistryEntry,
    checkpoint_dir_of,
    default_registry_dir,
    shipped_registry_dir,
    verify_entry_dir,
)

KINDS = ("auto", *POLICY_KINDS)


@dataclass(frozen=True)
class PolicyLocation:
    """Where an id or path resolved to.

    Attributes:
        path: the checkpoint directory (verified against its manifest when it has one).
        source: ``"directory"``, ``"registry"``, ``"shipped"`` or ``"hub"``.
        policy_id: the id with its resolved revision (``None`` for a plain directory).
        entry: the registry entry (``None`` for a directory or a Hub snapshot).
        policy_kind: the kind the publisher recorded, if any.
    """

    path: Path
    source: str
    policy_id: PolicyId | None = None
    entry: RegistryEntry | None = None
    policy_kind: str | None = None


def locate_policy(
    id_or_path: str | os.PathLike[str] | PolicyId,
    registry_dir: str | os.PathLike[str] | None = None,
    allow_hub: bool | None = None,
) -> PolicyLocation:
    """Find the checkpoint directory an id or a path names, verifying registry checksums on the way.

    Order: an existing directory (a training output directory or a checkpoint), the user registry
    (``registry_dir``, default :func:`default_registry_dir`), the shipped registry, and the Hugging Face Hub when
    ``allow_hub`` (default: the ``YOEO_ALLOW_HUB`` environment variable) is true.

    Raises:
        PolicyNotFoundError: nothing matched; the message lists every place looked at.
        RegistryIntegrityError: a matching registry entry or Hub snapshot fails its checksums.
    """
    if not isinstance(id_or_path, PolicyId):
        directory = Path(id_or_path)
        if directory.is_dir():
            path = checkpoint_dir_of(directory)
            kind = None
            if (path / MANIFEST_FILE).is_file():
                kind = verify_entry_dir(path, snapshot=True).get("policy_kind")
            return PolicyLocation(path, "directory", policy_kind=kind)
        looked = [f"directory {directory}: does not exist"]
        try:
            pid = parse_policy_id(str(id_or_path))
        except InvalidPolicyIdError as exc:
            raise PolicyNotFoundError(f"no policy {str(id_or_path)!r}: {looked[0]}, and it is not a policy id "
                                      f"({exc})") from exc
    else:
        pid, looked = id_or_path, []

    for registry, source in ((Registry(registry_dir or default_registry_dir()), "registry"),
                             (Registry(shipped_registry_dir(), read_only=True), "shipped")):
        if registry.find(pid) is not None:
            entry = registry.resolve(pid)
            return PolicyLocation(entry.path, source, entry.id, entry, entry.policy_kind)
        looked.append(registry.describe_absence(pid))

    if hub_allowed(allow_hub):
        try:
            snapshot = download_snapshot(pid)
        except PolicyNotFoundError as exc:
            looked.append(str(exc))
        else:
            kind = None
            if (snapshot / MANIFEST_FILE).is_file():
                manifest = verify_entry_dir(snapshot, snapshot=True)
                kind = manifest.get("policy_kind")
                if isinstance(manifest.get("revision"), str):
                    pid = pid.with_revision(manifest["revision"])
            return PolicyLocation(snapshot, "hub", pid, None, kind)
    else:
        looked.append(f"Hugging Face Hub: not searched (disabled; pass allow_hub=True or set {HUB_ENV}=1)")
    raise PolicyNotFoundError(f"policy {str(pid)!r} not found; looked in: " + "; ".join(looked))


def default_policy_kind(directory: str | os.PathLike[str]) -> str:
    """The policy a checkpoint gives with ``kind="auto"`` when no registry entry records one: the BC policy of a
    behaviour-cloning checkpoint, the actor of a YOEO one (the non-parametric policy of a slim YOEO checkpoint
    that holds no actor).

    Args:
        directory: a checkpoint directory or a training output directory holding ``checkpoint/``.

    Raises:
        CheckpointError: not a readable checkpoint.
    """
    path = checkpoint_dir_of(directory)
    config = read_config(path)
    algorithm = checkpoint_algorithm(config)
    if algorithm == "yoeo" and "actor" not in checkpoint_modules(config, path):
        return "nonparametric"
    return ALGORITHM_KINDS[algorithm][0]


def load_policy(
    id_or_path: str | os.PathLike[str] | PolicyId,
    kind: str = "auto",
    device: str | torch.device = "cpu",
    dataset: Any = None,
    registry_dir: str | os.PathLike[str] | None = None,
    allow_hub: bool | None = None,
    **kwargs: Any,
) -> Any:
    """Load a policy (or the critic) from a directory, a registry id or the Hugging Face Hub.

    Args:
        id_or_path: a training output directory, a checkpoint directory, or ``org/name[@revision]``.
        kind: for a YOEO checkpoint ``"actor"`` (:class:`~yoeo_policies.policies.ActorPolicy`),
            ``"nonparametric"`` (:class:`~yoeo_policies.policies.NonParametricPolicy`) or ``"critic"``
            (:class:`~yoeo_policies.policies.Critic`); for a behaviour-cloning checkpoint ``"bc"``
            (:class:`~yoeo_policies.policies.BCPolicy`); ``"auto"``: the kind the publisher recorded, else the
            checkpoint's own (see :func:`default_policy_kind`).
        device: where the networks go.
        dataset: the training dataset for the non-parametric policy (default: its recorded source).
        registry_dir: the user registry (default :func:`default_registry_dir`).
        allow_hub: search the Hugging Face Hub when the local places have nothing (default: ``YOEO_ALLOW_HUB``).
        **kwargs: passed to the non-parametric policy (``num_neighbours``, ``index``, ``verify_dataset``).

    Raises:
        ValueError: unknown ``kind``, or options for another kind.
        PolicyNotFoundError: nothing matched (the message lists where it looked).
        AlgorithmMismatchError: a kind of another algorithm than the checkpoint's (``"nonparametric"`` for a
            BC checkpoint, ``"bc"`` for a YOEO one).
        RegistryIntegrityError / CheckpointError: files that fail their checksums.
    """
    from ..policies import ActorPolicy, BCPolicy, Critic, NonParametricPolicy

    if kind not in KINDS:
        raise ValueError(f"unknown policy kind {kind!r}; choose one of {', '.join(KINDS)}")
    location = locate_policy(id_or_path, registry_dir=registry_dir, allow_hub=allow_hub)
    chosen = (location.policy_kind or default_policy_kind(location.path)) if kind == "auto" else kind
    if chosen != "nonparametric" and (dataset is not None or kwargs):
        extra = sorted(kwargs) + (["dataset"] if dataset is not None else [])
        raise ValueError(f"{', '.join(extra)} only apply to kind='nonparametric'; the {chosen} policy takes none")
    if chosen == "nonparametric":
        return NonParametricPolicy.from_pretrained(location.path, dataset=dataset, device=device, **kwargs)
    if chosen == "critic":
        return Critic.from_pretrained(location.path, device=device)
    if chosen == "bc":
        return BCPolicy.from_pretrained(location.path, device=device)
    return ActorPolicy.from_pretrained(location.path, device=device)
