"""This package's version as results and artefacts record it."""

from __future__ import annotations

from importlib import metadata


def package_version() -> str:
    """The installed ``yoeo-policies`` distribution's version; run from a source tree (on ``PYTHONPATH``, not
    pip-installed, as on the GPU machine) the tree's ``__version__``, marked as such."""
    try:
        return metadata.version("yoeo-policies")
    except metadata.PackageNotFoundError:
        from . import __version__

        return f"{__version__} (source tree, not installed)"
