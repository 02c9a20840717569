"""The recipe registry: recipe name -> generator, imported on first use.

A recipe is any callable with the signature of :class:`Recipe`. It returns the episodes in memory
(with their metadata); :func:`yoeo_policies.generation.generate_dataset` writes them as a local Minari
dataset, computes the checksum and statistics and updates the manifest. Recipes are registered by
``"module:function"`` strings so that registering one imports nothing; a module that is not there yet
(or whose optional dependencies are missing) fails only when its recipe is asked for.

To add recipes from another module, either add entries to :data:`RECIPES` here or call
:func:`register_recipe` (for example from a test).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Protocol

if TYPE_CHECKING:
    from ..data.episodes import EpisodeDataset
    from .manifest import DatasetManifest

__all__ = [
    "RECIPES",
    "Recipe",
    "RecipeNotAvailableError",
    "UnknownRecipeError",
    "get_recipe",
    "known_recipes",
    "register_recipe",
    "unregister_recipe",
]


class Recipe(Protocol):
    """The signature every generator has.

    Args:
        manifest: the dataset's manifest (``params`` holds the recipe parameters).
        size: number of transitions to produce (``None``: ``manifest.target_transitions``); the result
            must have exactly this many.
        seed: the run's seed; the data must be a function of (manifest, size, seed).
        device: torch device for any training or network inference (``"cpu"``, ``"cuda"``).
        progress: show progress bars.
        work_dir: a directory of the run's own for intermediate files (checkpoints, logs); it exists.

    Returns:
        the episodes (terminations and truncations as the environment reported them; an episode cut by
        the size is neither), with ``env_id`` set and ``metadata`` holding what the run wants recorded.
    """

    def __call__(
        self,
        manifest: "DatasetManifest",
        *,
        size: int | None,
        seed: int,
        device: str,
        progress: bool,
        work_dir: Path,
    ) -> "EpisodeDataset": ...


class UnknownRecipeError(ValueError):
    """A recipe name that is not registered."""


class RecipeNotAvailableError(ValueError):
    """The recipe cannot run in this project (for example: no source demonstrations)."""


_LOCOMOTION = "yoeo_policies.generation.locomotion"

RECIPES: dict[str, str | Recipe] = {
    "adroit.expert": "yoeo_policies.generation.adroit:generate_expert",
    "adroit.human": "yoeo_policies.generation.adroit:generate_human",
    "adroit.cloned": "yoeo_policies.generation.adroit:generate_cloned",
    "locomotion.random": f"{_LOCOMOTION}:generate_random",
    "locomotion.medium": f"{_LOCOMOTION}:generate_medium",
    "locomotion.medium-replay": f"{_LOCOMOTION}:generate_medium_replay",
    "locomotion.expert": f"{_LOCOMOTION}:generate_expert",
    "locomotion.medium-expert": f"{_LOCOMOTION}:generate_medium_expert",
    "kitchen.complete": "yoeo_policies.generation.kitchen:generate_complete",
    "kitchen.partial": "yoeo_policies.generation.kitchen:generate_partial",
    "kitchen.mixed": "yoeo_policies.generation.kitchen:generate_mixed",
}
"""Recipe name -> ``"module:function"`` (or the callable itself)."""


def register_recipe(
    name: str, target: str | Recipe | Callable[..., "EpisodeDataset"], *, replace: bool = False
) -> None:
    """Register ``target`` (a ``"module:function"`` string or a callable) under ``name``.

    Raises:
        ValueError: ``name`` is taken and ``replace`` is False, or a string target is not ``module:function``.
    """
    if name in RECIPES and not replace:
        raise ValueError(f"recipe {name!r} is already registered ({RECIPES[name]!r}); pass replace=True")
    if isinstance(target, str) and (target.count(":") != 1 or not all(target.split(":"))):
        raise ValueError(f"recipe target {target!r} must be 'module:function'")
    RECIPES[name] = target  # type: ignore[assignment]


def unregister_recipe(name: str) -> None:
    """Remove a recipe (no error when it is not registered)."""
    RECIPES.pop(name, None)


def known_recipes() -> list[str]:
    """Registered recipe names, sorted."""
    return sorted(RECIPES)


def get_recipe(name: str) -> Recipe:
    """The generator registered as ``name``, importing its module if needed.

    Raises:
        UnknownRecipeError: ``name`` is not registered (the message lists the known names).
        RecipeNotAvailableError: the module cannot be imported or lacks the function.
    """
    try:
        target = RECIPES[name]
    except KeyError:
        raise UnknownRecipeError(f"unknown recipe {name!r}; known recipes: {', '.join(known_recipes())}") from None
    if not isinstance(target, str):
        return target
    module_name, function_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise RecipeNotAvailableError(
            f"recipe {name!r} is registered as {target}, but {exc.name!r} cannot be imported: "
            "this installation does not include that generator"
        ) from exc
    function = getattr(module, function_name, None)
    if not callable(function):
        raise RecipeNotAvailableError(f"recipe {name!r}: {module_name} has no function {function_name!r}")
    return function
