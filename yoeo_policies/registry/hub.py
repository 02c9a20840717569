"""The Hugging Face Hub side of the registry: download a snapshot, upload a published revision.

``huggingface_hub`` is optional (the ``hub`` extra) and imported only when the Hub is used. Downloads happen only
when the user enabled them (``allow_hub=True`` or ``YOEO_ALLOW_HUB=1``); ``HF_HUB_OFFLINE=1`` makes them read the
local Hugging Face cache only.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import ModuleType
from typing import Any

from .errors import HubUnavailableError, PolicyNotFoundError
from .ids import PolicyId, parse_policy_id
from .store import Registry, default_registry_dir, shipped_registry_dir

HUB_ENV = "YOEO_ALLOW_HUB"
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("", "0", "false", "no", "off")


def hub_allowed(allow_hub: bool | None = None) -> bool:
    """``allow_hub`` when given, else whether ``YOEO_ALLOW_HUB`` is set to a true value (``1``/``true``/...)."""
    if allow_hub is not None:
        return bool(allow_hub)
    value = os.environ.get(HUB_ENV, "").strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise ValueError(f"{HUB_ENV}={os.environ.get(HUB_ENV)!r} is neither true ({'/'.join(_TRUE)}) nor false "
                     f"({'/'.join(v for v in _FALSE if v)} or empty)")


def _hub() -> ModuleType:
    try:
        import huggingface_hub
    except ImportError as exc:
        raise HubUnavailableError(
            "the Hugging Face Hub needs the huggingface_hub package: pip install 'yoeo-policies[hub]'"
        ) from exc
    return huggingface_hub


def download_snapshot(policy_id: str | PolicyId) -> Path:
    """Download (or, with ``HF_HUB_OFFLINE=1``, find in the local cache) the Hub repository ``org/name`` at the
    id's revision (a branch or tag such as ``r3``; ``main`` when none).

    Raises:
        HubUnavailableError: ``huggingface_hub`` is not installed.
        PolicyNotFoundError: the Hub (or the offline cache) has no such repository or revision.
    """
    pid = parse_policy_id(policy_id)
    hub = _hub()
    revision = None if pid.wants_latest else pid.revision
    try:
        return Path(hub.snapshot_download(repo_id=pid.repo_id, revision=revision))
    except (OSError, ValueError) as exc:  # the Hub's not-found, offline and HTTP errors derive from these
        raise PolicyNotFoundError(f"Hugging Face Hub: {pid.repo_id} at revision {revision or 'main'}: "
                                  f"{type(exc).__name__}: {exc}") from exc


def push_to_hub(
    policy_id: str | PolicyId,
    repo_id: str | None = None,
    token: str | None = None,
    *,
    registry_dir: str | os.PathLike[str] | None = None,
    private: bool | None = None,
) -> dict[str, Any]:
    """Upload a published revision (verified first) to the Hugging Face Hub and tag it with its revision name,
    so that ``org/name@r3`` names the same files locally and on the Hub.

    Args:
        policy_id: a published id, ``org/name[@revision]`` (the user registry is searched, then the shipped one).
        repo_id: the Hub repository (default the id's ``org/name``).
        token: a Hub token (default: huggingface_hub's own lookup).
        registry_dir: the user registry (default :func:`default_registry_dir`).
        private: create the repository private (when it does not exist yet).

    Returns:
        ``{"repo_id", "revision", "commit", "url"}``.
    """
    pid = parse_policy_id(policy_id)
    target = parse_policy_id(repo_id) if repo_id is not None else pid.with_revision(None)
    if target.revision is not None:
        raise ValueError(f"repo_id {repo_id!r} must be 'org/name' without a revision")
    registries = [Registry(registry_dir or default_registry_dir()), Registry(shipped_registry_dir(), read_only=True)]
    entry = None
    for registry in registries:
        if registry.find(pid) is not None:
            entry = registry.resolve(pid)
            break
    if entry is None:
        raise PolicyNotFoundError(f"cannot push {pid}: not published locally; looked in "
                                  + "; ".join(r.describe_absence(pid) for r in registries))
    api = _hub().HfApi(token=token)
    api.create_repo(target.repo_id, private=private, exist_ok=True)
    commit = api.upload_folder(repo_id=target.repo_id, folder_path=str(entry.path),
                               commit_message=f"yoeo-policies: publish {entry.id}",
                               ignore_patterns=[".*"])
    api.create_tag(target.repo_id, tag=entry.revision, revision=getattr(commit, "oid", None),
                   tag_message=f"yoeo-policies revision {entry.id}")
    return {"repo_id": target.repo_id, "revision": entry.revision, "commit": getattr(commit, "oid", None),
            "url": getattr(commit, "commit_url", None)}
