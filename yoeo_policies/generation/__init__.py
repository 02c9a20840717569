"""Datasets made here by the D4RL recipes, stored as local Minari datasets.

Each dataset has a manifest (``datasets/<family>/<name>.json``: id, env, recipe and parameters, behaviour
policy, seeds, target size, reference scores, and after generation its statistics and checksum), a recipe
registered by name (``recipes``), and is made by :func:`generate_dataset` (``yoeo datasets generate ID``)::

    from yoeo_policies.generation import generate_dataset, load_generated
    generate_dataset("yoeo-gen/door/human-v0")
    data = load_generated("yoeo-gen/door/human-v0")      # checked against the recorded sha256
"""

from __future__ import annotations

from .manifest import (
    DATASET_NAMESPACE,
    DATASETS_DIR_ENV,
    BehaviourPolicy,
    DatasetManifest,
    GenerationRecord,
    ManifestError,
    TinyVariant,
    UnknownDatasetError,
    find_manifest,
    iter_manifests,
    load_manifest,
    manifests_dir,
    save_manifest,
)
from .recipes import (
    RECIPES,
    Recipe,
    RecipeNotAvailableError,
    UnknownRecipeError,
    get_recipe,
    known_recipes,
    register_recipe,
    unregister_recipe,
)
from .runner import (
    ChecksumMismatchError,
    GenerationResult,
    assemble_generated,
    dataset_rows,
    dataset_statistics,
    generate_dataset,
    load_generated,
)

__all__ = [
    "DATASETS_DIR_ENV",
    "DATASET_NAMESPACE",
    "RECIPES",
    "BehaviourPolicy",
    "ChecksumMismatchError",
    "DatasetManifest",
    "GenerationRecord",
    "GenerationResult",
    "ManifestError",
    "Recipe",
    "RecipeNotAvailableError",
    "TinyVariant",
    "assemble_generated",
    "UnknownDatasetError",
    "UnknownRecipeError",
    "dataset_rows",
    "dataset_statistics",
    "find_manifest",
    "generate_dataset",
    "get_recipe",
    "iter_manifests",
    "known_recipes",
    "load_generated",
    "load_manifest",
    "manifests_dir",
    "register_recipe",
    "save_manifest",
    "unregister_recipe",
]
