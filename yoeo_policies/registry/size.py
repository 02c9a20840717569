"""How many bytes a registry takes: every file under its root, and each revision's share.

The shipped registry (``yoeo_policies/pretrained/``) travels inside the package, so a release checks it against
:data:`SHIPPED_REGISTRY_BUDGET_BYTES` (``yoeo registry size``; ``tests/test_registry_slim.py`` does it on every test
run). A slim YOEO revision of an Adroit-sized task (``q`` + ``actor``, float32) is about 2.0 MB, the full checkpoint
about 9.2 MB, a BC revision about 0.34 MB.
"""

from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .store import MANIFEST_FILE

#: The size the shipped registry must stay under: 30 MB (decimal megabytes, 30,000,000 bytes).
SHIPPED_REGISTRY_BUDGET_BYTES = 30_000_000


@dataclass(frozen=True)
class RevisionSize:
    """One revision directory's files.

    Attributes:
        id: ``org/name@revision`` (from its place under the root).
        path: the revision directory.
        bytes: the sum of its files' sizes.
        files: each file's size, by path relative to the revision.
        slim: the manifest's ``contents.slim`` (``None`` when it records none or cannot be read).
    """

    id: str
    path: Path
    bytes: int
    files: dict[str, int]
    slim: bool | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {"id": self.id, "path": str(self.path), "bytes": self.bytes, "files": dict(self.files),
                "slim": self.slim}


@dataclass(frozen=True)
class RegistrySize:
    """The bytes of a registry root (see :func:`registry_size`).

    Attributes:
        root: the registry directory.
        total_bytes: every regular file under the root (revisions, ``latest`` pointers, READMEs, locks, left-over
            staging), symbolic links counted by their own size and not followed.
        file_count: the number of those files.
        revisions: each revision directory (one holding ``manifest.json`` at ``ORG/NAME/REVISION/``), by id.
    """

    root: Path
    total_bytes: int
    file_count: int
    revisions: tuple[RevisionSize, ...]

    @property
    def revision_bytes(self) -> int:
        """The bytes inside revision directories."""
        return sum(revision.bytes for revision in self.revisions)

    @property
    def other_bytes(self) -> int:
        """The bytes outside revision directories (READMEs, ``latest`` pointers, locks)."""
        return self.total_bytes - self.revision_bytes

    def within(self, budget_bytes: int) -> bool:
        """Whether the whole root is smaller than ``budget_bytes``."""
        return self.total_bytes < budget_bytes

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {"root": str(self.root), "total_bytes": self.total_bytes, "file_count": self.file_count,
                "revision_bytes": self.revision_bytes, "other_bytes": self.other_bytes,
                "revisions": [revision.to_dict() for revision in self.revisions]}

    def table(self, budget_bytes: int | None = None) -> str:
        """A text report: one line per revision, then the total (and the budget, when given)."""
        lines = []
        if self.revisions:
            width = max(len(r.id) for r in self.revisions)
            lines += [f"{'revision'.ljust(width)}  {'bytes':>12}  {'MB':>8}  slim",
                      f"{'-' * width}  {'-' * 12}  {'-' * 8}  ----"]
            lines += [f"{r.id.ljust(width)}  {r.bytes:>12,}  {r.bytes / 1e6:>8.3f}  "
                      f"{'-' if r.slim is None else 'yes' if r.slim else 'no'}" for r in self.revisions]
        else:
            lines.append("(no published revisions)")
        lines.append(f"total {self.total_bytes:,} bytes ({self.total_bytes / 1e6:.3f} MB) in {self.file_count} "
                     f"files under {self.root}: {self.revision_bytes:,} in {len(self.revisions)} revisions, "
                     f"{self.other_bytes:,} other")
        if budget_bytes is not None:
            left = budget_bytes - self.total_bytes
            verdict = f"within, {left:,} bytes left" if self.within(budget_bytes) else f"OVER by {-left:,} bytes"
            lines.append(f"budget {budget_bytes:,} bytes ({budget_bytes / 1e6:g} MB): {verdict}")
        return "\n".join(lines)


def _file_sizes(directory: Path) -> dict[str, int]:
    """Size of every non-directory entry below ``directory`` (links not followed), by POSIX relative path."""
    sizes: dict[str, int] = {}
    for base, dirs, files in os.walk(directory, followlinks=False):
        for name in files + [d for d in dirs if os.path.islink(os.path.join(base, d))]:
            path = Path(base, name)
            info = path.lstat()
            if not stat.S_ISDIR(info.st_mode):
                sizes[path.relative_to(directory).as_posix()] = info.st_size
    return sizes


def _manifest_slim(revision: Path) -> bool | None:
    try:
        contents = json.loads((revision / MANIFEST_FILE).read_text(encoding="utf-8")).get("contents")
    except (OSError, UnicodeDecodeError, ValueError, AttributeError):
        return None
    slim = contents.get("slim") if isinstance(contents, dict) else None
    return slim if isinstance(slim, bool) else None


def registry_size(root: str | os.PathLike[str]) -> RegistrySize:
    """Measure a registry root: the size of every file under it, and of each revision directory.

    Nothing is verified (``Registry.resolve`` does that); a root that does not exist measures 0 bytes.

    Args:
        root: a registry directory (e.g. :func:`~yoeo_policies.registry.shipped_registry_dir`).
    """
    root = Path(root).expanduser()
    if not root.is_dir():
        return RegistrySize(root, 0, 0, ())
    sizes = _file_sizes(root)
    revisions: list[RevisionSize] = []
    for relative in sorted(sizes):
        parts = relative.split("/")
        if len(parts) == 4 and parts[3] == MANIFEST_FILE:
            org, name, revision = parts[:3]
            prefix = f"{org}/{name}/{revision}/"
            files = {key[len(prefix):]: value for key, value in sizes.items() if key.startswith(prefix)}
            path = root / org / name / revision
            revisions.append(RevisionSize(f"{org}/{name}@{revision}", path, sum(files.values()), files,
                                          _manifest_slim(path)))
    return RegistrySize(root, sum(sizes.values()), len(sizes), tuple(revisions))
