"""Policy ids: Hugging Face-like ``org/name[@revision]``, checked so that no id can name a path outside a registry."""

from __future__ import annotations

import re
from dataclasses import dataclass

#: The revision name that means "the newest published revision".
LATEST = "latest"

_MAX_PART = 96
_ALLOWED = re.compile(r"[A-Za-z0-9._-]")


class InvalidPolicyIdError(ValueError):
    """A policy id or revision is malformed or could name a path outside the registry."""


@dataclass(frozen=True)
class PolicyId:
    """A parsed policy id.

    Attributes:
        org: the organisation (first part of ``org/name``).
        name: the policy's name.
        revision: ``None`` (or ``"latest"``) for the newest revision, else a revision name such as ``"r3"``.
    """

    org: str
    name: str
    revision: str | None = None

    def __post_init__(self) -> None:
        _check_part(self.org, "organisation", f"{self.org}/{self.name}")
        _check_part(self.name, "name", f"{self.org}/{self.name}")
        if self.revision is not None:
            check_revision(self.revision)

    @property
    def repo_id(self) -> str:
        """``org/name`` without the revision (the Hugging Face repo id)."""
        return f"{self.org}/{self.name}"

    @property
    def wants_latest(self) -> bool:
        """The id names no particular revision."""
        return self.revision in (None, LATEST)

    def with_revision(self, revision: str | None) -> "PolicyId":
        """The same policy at another revision."""
        return PolicyId(self.org, self.name, revision)

    def __str__(self) -> str:
        return self.repo_id if self.revision is None else f"{self.repo_id}@{self.revision}"


def _problem(part: str, what: str) -> str | None:
    """Why ``part`` is not a safe id component, or ``None`` when it is."""
    if not part:
        return f"the {what} is empty"
    if part in (".", ".."):
        return f"the {what} {part!r} is a relative path component"
    if ".." in part:
        return f"the {what} {part!r} contains '..'"
    bad = sorted({c for c in part if not _ALLOWED.fullmatch(c)})
    if bad:
        odd = ", ".join(repr(c) for c in bad)
        return f"the {what} {part!r} contains {odd} (allowed: letters, digits, '.', '_', '-')"
    if not part[0].isalnum() or not part[-1].isalnum():
        return f"the {what} {part!r} must start and end with a letter or a digit"
    if len(part) > _MAX_PART:
        return f"the {what} is {len(part)} characters long (at most {_MAX_PART})"
    return None


def _check_part(part: str, what: str, text: str) -> None:
    if not isinstance(part, str):
        raise InvalidPolicyIdError(f"policy id {text!r}: the {what} must be a string, got {type(part).__name__}")
    problem = _problem(part, what)
    if problem:
        raise InvalidPolicyIdError(f"policy id {text!r}: {problem}")


def check_revision(revision: str) -> str:
    """``revision`` if it is a safe revision name (same characters as an id part), else ``InvalidPolicyIdError``."""
    if not isinstance(revision, str):
        raise InvalidPolicyIdError(f"a revision must be a string, got {type(revision).__name__}")
    problem = _problem(revision, "revision")
    if problem:
        raise InvalidPolicyIdError(f"revision {revision!r}: {problem}")
    return revision


def parse_policy_id(text: str | PolicyId) -> PolicyId:
    """Parse ``org/name`` or ``org/name@revision``.

    Each part may hold letters, digits, ``.``, ``_`` and ``-``, must start and end with a letter or digit, and
    may not contain ``..``; there is exactly one ``/`` and at most one ``@``.

    Raises:
        InvalidPolicyIdError: naming what is wrong (absolute path, ``..``, empty part, odd character, ...).
    """
    if isinstance(text, PolicyId):
        return text
    if not isinstance(text, str):
        raise InvalidPolicyIdError(f"a policy id must be a string like 'org/name', got {type(text).__name__}")
    if not text:
        raise InvalidPolicyIdError("the policy id is empty; expected 'org/name' or 'org/name@revision'")
    if text.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:[\\/]", text):
        raise InvalidPolicyIdError(f"policy id {text!r} is an absolute path; expected 'org/name[@revision]'")
    if text.startswith("~"):
        raise InvalidPolicyIdError(f"policy id {text!r} is a home-directory path; expected 'org/name[@revision]'")
    if text.count("@") > 1:
        raise InvalidPolicyIdError(f"policy id {text!r} has more than one '@'; expected 'org/name@revision'")
    repo, _, revision = text.partition("@")
    if "@" in text and not revision:
        raise InvalidPolicyIdError(f"policy id {text!r}: the revision after '@' is empty")
    slashes = repo.count("/")
    if slashes == 0:
        raise InvalidPolicyIdError(f"policy id {text!r} has no '/'; expected 'org/name[@revision]'")
    if slashes > 1:
        raise InvalidPolicyIdError(f"policy id {text!r} has more than one '/'; expected 'org/name[@revision]'")
    org, name = repo.split("/")
    _check_part(org, "organisation", text)
    _check_part(name, "name", text)
    if revision:
        problem = _problem(revision, "revision")
        if problem:
            raise InvalidPolicyIdError(f"policy id {text!r}: {problem}")
    return PolicyId(org, name, revision or None)
