"""Policies of jobs: resolved through the registry (``load_policy``) and checked against the task at submission."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from evaluation.service.jobs import JobSpec, JobSpecError


class UnknownPolicyError(LookupError):
    """A job names a policy that is neither a checkpoint directory nor a registry id that resolves."""


def load_job_policy(policy: str, kind: str = "auto", device: str = "cpu",
                    registry_dir: str | os.PathLike[str] | None = None, allow_hub: bool | None = None) -> Any:
    """``yoeo_policies.registry.load_policy`` for a job (a registry id or a checkpoint directory)."""
    from yoeo_policies.registry import load_policy

    return load_policy(policy, kind=kind, device=device, registry_dir=registry_dir, allow_hub=allow_hub)


def resolve_job(spec: JobSpec, registry_dir: str | os.PathLike[str] | None = None,
                allow_hub: bool | None = None) -> JobSpec:
    """Check that the job's policy loads and fits its task; returns the spec with the policy pinned: a registry id
    to the revision it resolves to now (``org/name@r3``), a directory to its absolute checkpoint path.

    Raises:
        UnknownPolicyError: the policy is not found (the message says where it was looked for).
        JobSpecError: it does not load, its spaces do not match the task, or ``publish`` cannot be honoured
            (not a user-registry id, another task than the checkpoint's, a shortened episode limit).
    """
    from evaluation.policy import PolicyAdapter
    from evaluation.tasks import get_task
    from yoeo_policies.registry import PolicyNotFoundError, locate_policy

    spec = spec.validated()
    try:
        location = locate_policy(spec.policy, registry_dir=registry_dir, allow_hub=allow_hub)
    except PolicyNotFoundError as exc:
        raise UnknownPolicyError(f"unknown policy {spec.policy!r}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - integrity and id errors are the submitter's to fix
        raise JobSpecError(f"policy {spec.policy!r} cannot be used: {exc}") from None
    pinned = str(location.policy_id) if location.policy_id is not None else str(location.path.resolve())
    if spec.publish and location.source != "registry":
        where = ("a checkpoint directory" if location.source == "directory"
                 else f"found in the {location.source} registry")
        raise JobSpecError(f"publish=true attaches results to a policy of the local registry, but {spec.policy!r} "
                           f"is {where}; publish the checkpoint first (yoeo publish DIR --id org/name)")
    try:
        policy = load_job_policy(pinned, spec.policy_kind, device="cpu", registry_dir=registry_dir,
                                 allow_hub=allow_hub)
        task = get_task(spec.task)
        PolicyAdapter(policy, spec.policy).check_spaces(task)
    except Exception as exc:  # noqa: BLE001 - reported to the submitter
        raise JobSpecError(f"policy {spec.policy!r} cannot be evaluated on {spec.task}: {exc}") from None
    if spec.publish:
        env_id = getattr(policy, "env_id", None)
        if env_id is not None and env_id != spec.task:
            raise JobSpecError(f"publish=true: {spec.policy!r} was trained for {env_id}, so results on {spec.task} "
                               "cannot be attached to it")
        if spec.max_episode_steps not in (None, task.max_episode_steps):
            raise JobSpecError(f"publish=true needs full-length episodes ({task.max_episode_steps} steps on "
                               f"{spec.task}); max_episode_steps={spec.max_episode_steps} scores are not comparable")
    return dataclasses.replace(spec, policy=pinned)
