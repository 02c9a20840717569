"""The registry's exceptions."""

from __future__ import annotations

from ..checkpoint import CheckpointError
from .ids import InvalidPolicyIdError


class RegistryError(RuntimeError):
    """A registry operation cannot be done (read-only registry, malformed entry or results, ...)."""


class RevisionExistsError(RegistryError):
    """The revision is already published; published revisions are never overwritten."""


class ReadOnlyRegistryError(RegistryError):
    """A write to a read-only registry (the one shipped inside the package)."""


class RegistryIntegrityError(CheckpointError):
    """A registry entry's files do not match its manifest: missing, extra, resized or altered files."""


class InvalidEvalResultsError(ValueError):
    """Evaluation results to attach are malformed, inconsistent or for another task than the checkpoint's."""


class PolicyNotFoundError(LookupError):
    """No directory, registry entry or Hub repository matches a policy id; the message lists where it looked."""


class HubUnavailableError(RegistryError, ImportError):
    """The Hugging Face Hub was asked for but ``huggingface_hub`` is not installed."""


__all__ = [
    "HubUnavailableError",
    "InvalidEvalResultsError",
    "InvalidPolicyIdError",
    "PolicyNotFoundError",
    "ReadOnlyRegistryError",
    "RegistryError",
    "RegistryIntegrityError",
    "RevisionExistsError",
]
