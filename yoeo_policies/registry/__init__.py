"""The policy registry: publish checkpoints with their scores, resolve ``org/name[@revision]`` ids, load policies.

Public surface::

    from yoeo_policies.registry import (Registry, RegistryEntry, load_policy, parse_policy_id, push_to_hub,
                                        default_registry_dir, shipped_registry_dir, registry_size)

Modules: :mod:`.ids` (id parsing), :mod:`.store` (the on-disk registry), :mod:`.model_card` (``eval_results.json``
and ``README.md``), :mod:`.hub` (Hugging Face Hub), :mod:`.loader` (``load_policy``), :mod:`.size` (bytes of a
registry root against the shipped registry's budget).
"""

from __future__ import annotations

from .errors import (
    HubUnavailableError,
    InvalidEvalResultsError,
    InvalidPolicyIdError,
    PolicyNotFoundError,
    ReadOnlyRegistryError,
    RegistryError,
    RegistryIntegrityError,
    RevisionExistsError,
)
from .hub import download_snapshot, hub_allowed, push_to_hub
from .ids import LATEST, PolicyId, parse_policy_id
from .loader import PolicyLocation, default_policy_kind, load_policy, locate_policy
from .size import SHIPPED_REGISTRY_BUDGET_BYTES, RegistrySize, RevisionSize, registry_size
from .store import (
    ALGORITHM_KINDS,
    POLICY_KINDS,
    Registry,
    RegistryEntry,
    default_registry_dir,
    shipped_registry_dir,
    verify_entry_dir,
)

__all__ = [
    "ALGORITHM_KINDS",
    "HubUnavailableError",
    "InvalidEvalResultsError",
    "InvalidPolicyIdError",
    "LATEST",
    "POLICY_KINDS",
    "PolicyId",
    "PolicyLocation",
    "PolicyNotFoundError",
    "ReadOnlyRegistryError",
    "Registry",
    "RegistryEntry",
    "RegistryError",
    "RegistryIntegrityError",
    "RegistrySize",
    "RevisionExistsError",
    "RevisionSize",
    "SHIPPED_REGISTRY_BUDGET_BYTES",
    "default_policy_kind",
    "default_registry_dir",
    "download_snapshot",
    "hub_allowed",
    "load_policy",
    "locate_policy",
    "parse_policy_id",
    "push_to_hub",
    "registry_size",
    "shipped_registry_dir",
    "verify_entry_dir",
]
