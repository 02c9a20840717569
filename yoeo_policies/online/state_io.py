"""Nested state (model and optimiser state dicts, RNG states) as one safetensors file plus JSON, no pickle."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping

import torch
from safetensors.torch import load as safetensors_load
from safetensors.torch import save as safetensors_save

from .._io import atomic_write_bytes, atomic_write_json, replace_directory

_TENSOR = "__tensor__"
_TUPLE = "__tuple__"


class RunStateError(RuntimeError):
    """A run directory's checkpoint or export is missing, incomplete, corrupted or of another format."""


def flatten(obj: Any, prefix: str, tensors: dict[str, torch.Tensor]) -> Any:
    """JSON skeleton of ``obj`` with every tensor moved into ``tensors`` under a dotted key."""
    if isinstance(obj, torch.Tensor):
        tensors[prefix] = obj.detach().to("cpu").contiguous()
        return {_TENSOR: prefix}
    if isinstance(obj, Mapping):
        return {str(k): flatten(v, f"{prefix}.{k}", tensors) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return {_TUPLE: [flatten(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [flatten(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} at {prefix} (only tensors and JSON values)")


def unflatten(skeleton: Any, tensors: Mapping[str, torch.Tensor], int_keys: bool = False) -> Any:
    """Inverse of :func:`flatten` (``int_keys``: dict keys that look like integers become ints, as in
    optimiser ``state`` dicts)."""
    if isinstance(skeleton, dict):
        if set(skeleton) == {_TENSOR}:
            key = skeleton[_TENSOR]
            if key not in tensors:
                raise RunStateError(f"tensor {key!r} is missing from the checkpoint")
            return tensors[key]
        if set(skeleton) == {_TUPLE}:
            return tuple(unflatten(v, tensors, int_keys) for v in skeleton[_TUPLE])
        return {(int(k) if int_keys and k.lstrip("-").isdigit() else k): unflatten(v, tensors, int_keys)
                for k, v in skeleton.items()}
    if isinstance(skeleton, list):
        return [unflatten(v, tensors, int_keys) for v in skeleton]
    return skeleton


def optimizer_state(optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """``optimizer.state_dict()`` with integer parameter keys made strings (JSON keys)."""
    state = optimizer.state_dict()
    return {"state": {str(k): v for k, v in state["state"].items()}, "param_groups": state["param_groups"]}


def load_optimizer_state(optimizer: torch.optim.Optimizer, saved: Mapping[str, Any]) -> None:
    """Load what :func:`optimizer_state` produced (after :func:`unflatten`)."""
    state = {int(k): dict(v) for k, v in saved["state"].items()}
    device = next((p.device for g in optimizer.param_groups for p in g["params"]), torch.device("cpu"))
    fresh = optimizer.state_dict()["param_groups"]
    groups = []
    for new, old in zip(fresh, saved["param_groups"], strict=True):
        group = dict(old)
        group["params"] = new["params"]
        for key in ("capturable", "fused", "foreach"):
            if key in new:
                group[key] = new[key]
        groups.append(group)
    for entries in state.values():
        for key, value in entries.items():
            if isinstance(value, torch.Tensor) and key != "step":
                entries[key] = value.to(device)
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def file_entry(path: Path) -> dict[str, Any]:
    data = Path(path).read_bytes()
    return {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}


def write_tensors(path: Path, tensors: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    """Atomic safetensors write; returns ``{"sha256", "bytes"}`` of the file."""
    data = safetensors_save({k: v.contiguous() for k, v in tensors.items()}, metadata={"format": "pt"})
    atomic_write_bytes(path, data)
    return {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}


def read_tensors(path: Path, entry: Mapping[str, Any] | None) -> dict[str, torch.Tensor]:
    """Read a safetensors file after checking its size and sha256 against ``entry``."""
    path = Path(path)
    if not path.is_file():
        raise RunStateError(f"{path} is missing")
    data = path.read_bytes()
    if entry is not None:
        if "bytes" in entry and len(data) != int(entry["bytes"]):
            raise RunStateError(f"{path} has {len(data)} bytes, {entry['bytes']} recorded: truncated or altered")
        digest = hashlib.sha256(data).hexdigest()
        if digest != entry["sha256"]:
            raise RunStateError(f"{path} has sha256 {digest}, {entry['sha256']} recorded: corrupted or altered")
    try:
        return safetensors_load(data)
    except Exception as exc:  # safetensors raises its own error types for malformed files
        raise RunStateError(f"{path} is not a readable safetensors file: {exc}") from exc


def read_json(path: Path, what: str) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise RunStateError(f"{what}: {path} is missing")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise RunStateError(f"{what}: {path} is not valid JSON ({exc})") from exc


__all__ = [
    "RunStateError", "flatten", "unflatten", "optimizer_state", "load_optimizer_state", "file_entry",
    "write_tensors", "read_tensors", "read_json", "replace_directory", "atomic_write_json",
]
