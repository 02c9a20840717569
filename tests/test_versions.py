"""Recorded package versions name yoeo-policies also when it runs from a source tree (PYTHONPATH, no install)."""

from __future__ import annotations

from importlib import metadata

import pytest

import yoeo_policies
from evaluation import results
from yoeo_policies import checkpoint


@pytest.fixture
def not_installed(monkeypatch):
    real = metadata.version

    def version(dist: str) -> str:
        if dist == "yoeo-policies":
            raise metadata.PackageNotFoundError(dist)
        return real(dist)

    monkeypatch.setattr(metadata, "version", version)
    monkeypatch.setattr(checkpoint.importlib_metadata, "version", version)


def test_source_tree_version_is_recorded(not_installed):
    expected = f"{yoeo_policies.__version__} (source tree, not installed)"
    assert results.package_versions()["yoeo-policies"] == expected
    assert checkpoint.package_versions()["yoeo_policies"] == expected
    assert results.package_versions()["numpy"] == metadata.version("numpy")


def test_installed_version_is_recorded_as_is():
    assert results.package_versions()["yoeo-policies"] == metadata.version("yoeo-policies")
    assert checkpoint.package_versions()["yoeo_policies"] == metadata.version("yoeo-policies")
