"""Named, JSON-serialisable observation adapters: environment observation -> one flat float vector.

Every dataset source and every policy sees observations through an adapter, and the adapter's JSON description is
stored with the data and the checkpoint, so a policy trained on flattened data flattens live observations the same
way.

- ``IdentityAdapter``: the observation already is a flat vector (``Box`` of shape ``(d,)``).
- ``DictFlattenAdapter``: a (possibly nested) gymnasium ``Dict`` of ``Box`` leaves, e.g. FrankaKitchen-v1's
  ``{"observation", "achieved_goal": Dict, "desired_goal": Dict}``. Leaves are concatenated depth-first with the keys
  of every level sorted lexicographically, each leaf flattened in C order. For a ``Dict`` space built from a plain
  dict this is exactly ``gymnasium.spaces.flatten``'s order (gymnasium sorts such keys too). The order is also
  written out in ``to_json()["leaves"]``.

Outputs are float32; numpy in gives numpy out, torch in gives torch out (on the input's device). Leading batch
dimensions are kept: leaves of shape ``batch + leaf_shape`` give ``batch + (flat_dim,)``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, Union

import gymnasium as gym
import numpy as np
import torch

Array = Union[np.ndarray, torch.Tensor]

KEY_SEPARATOR = "/"


class ObservationAdapter(ABC):
    """Maps raw environment observations to flat float32 vectors."""

    type_name: ClassVar[str]

    @property
    @abstractmethod
    def flat_dim(self) -> int | None:
        """Length of the flat vector (``None`` when an identity adapter was made without a known size)."""

    @abstractmethod
    def __call__(self, observation: Any) -> Array:
        """Flatten one observation or a batch of them."""

    @abstractmethod
    def to_json(self) -> dict[str, Any]:
        """JSON-serialisable description; ``adapter_from_json(a.to_json())`` rebuilds an equal adapter."""

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ObservationAdapter) and self.to_json() == other.to_json()

    def __hash__(self) -> int:
        return hash(repr(self.to_json()))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.to_json()})"


def _as_float32(value: Any) -> Array:
    if isinstance(value, torch.Tensor):
        return value.to(torch.float32)
    return np.asarray(value, dtype=np.float32)


class IdentityAdapter(ObservationAdapter):
    """Passes flat observations through, cast to float32, checking the last dimension when ``dim`` is known."""

    type_name = "identity"

    def __init__(self, dim: int | None = None) -> None:
        if dim is not None and (not isinstance(dim, (int, np.integer)) or dim < 1):
            raise ValueError(f"IdentityAdapter dim must be a positive int or None, got {dim!r}")
        self._dim = None if dim is None else int(dim)

    @property
    def flat_dim(self) -> int | None:
        return self._dim

    def __call__(self, observation: Any) -> Array:
        if isinstance(observation, Mapping):
            raise TypeError(
                f"IdentityAdapter got a dict observation with keys {sorted(observation)}; use DictFlattenAdapter "
                "(adapter_for_space(env.observation_space) picks it)"
            )
        out = _as_float32(observation)
        if out.ndim == 0:
            raise ValueError("IdentityAdapter expects observations of shape (..., dim), got a scalar")
        if self._dim is not None and out.shape[-1] != self._dim:
            raise ValueError(
                f"IdentityAdapter expects observations of shape (..., {self._dim}), got shape {tuple(out.shape)}"
            )
        return out

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": self.type_name}
        if self._dim is not None:
            out["flat_dim"] = self._dim
        return out


class DictFlattenAdapter(ObservationAdapter):
    """Concatenates the leaves of a nested dict observation in a fixed order.

    Args:
        leaves: ``(key_path, shape)`` pairs in output order; ``key_path`` is a sequence of keys from the top-level
            dict down to the leaf, e.g. ``("achieved_goal", "kettle")``. ``from_space`` builds them in the
            documented sorted depth-first order.
        strict: when True, an observation with keys that no leaf reads is rejected (it usually means the adapter
            belongs to another environment or task set).
    """

    type_name = "dict_flatten"

    def __init__(self, leaves: Sequence[tuple[Sequence[str], Sequence[int]]], strict: bool = True) -> None:
        if not leaves:
            raise ValueError("DictFlattenAdapter needs at least one leaf")
        parsed: list[tuple[tuple[str, ...], tuple[int, ...]]] = []
        for path, shape in leaves:
            path_t = tuple(str(k) for k in path)
            shape_t = tuple(int(s) for s in shape)
            if not path_t:
                raise ValueError("a leaf key path must name at least one key")
            if any(s < 0 for s in shape_t):
                raise ValueError(f"leaf {KEY_SEPARATOR.join(path_t)!r} has a negative dimension in {shape_t}")
            parsed.append((path_t, shape_t))
        paths = [p for p, _ in parsed]
        if len(set(paths)) != len(paths):
            raise ValueError("DictFlattenAdapter leaves repeat a key path")
        for p in paths:
            for q in paths:
                if p != q and q[: len(p)] == p:
                    raise ValueError(f"leaf {KEY_SEPARATOR.join(p)!r} is also a dict holding other leaves")
        self._leaves = parsed
        self._sizes = [math.prod(shape) for _, shape in parsed]
        self._strict = bool(strict)
        self._tree = self._key_tree(paths)

    @staticmethod
    def _key_tree(paths: list[tuple[str, ...]]) -> dict[str, Any]:
        tree: dict[str, Any] = {}
        for path in paths:
            node = tree
            for key in path[:-1]:
                node = node.setdefault(key, {})
            node[path[-1]] = None
        return tree

    @classmethod
    def from_space(cls, space: gym.spaces.Dict, strict: bool = True) -> "DictFlattenAdapter":
        """Leaves of a (nested) ``Dict`` of ``Box`` spaces, keys sorted at every level."""
        leaves: list[tuple[tuple[str, ...], tuple[int, ...]]] = []

        def visit(sub: gym.Space, path: tuple[str, ...]) -> None:
            if isinstance(sub, gym.spaces.Dict):
                if not sub.spaces:
                    raise ValueError(f"Dict space at {KEY_SEPARATOR.join(path) or '<root>'!r} is empty")
                for key in sorted(sub.spaces):
                    visit(sub.spaces[key], path + (str(key),))
            elif isinstance(sub, gym.spaces.Box):
                leaves.append((path, tuple(sub.shape)))
            else:
                raise ValueError(
                    f"cannot flatten {type(sub).__name__} space at key {KEY_SEPARATOR.join(path)!r}: "
                    "only Box leaves are supported"
                )

        if not isinstance(space, gym.spaces.Dict):
            raise ValueError(f"DictFlattenAdapter.from_space needs a Dict space, got {type(space).__name__}")
        visit(space, ())
        return cls(leaves, strict=strict)

    @property
    def flat_dim(self) -> int:
        return sum(self._sizes)

    @property
    def keys(self) -> list[str]:
        """Leaf key paths in output order, joined with ``/``."""
        return [KEY_SEPARATOR.join(path) for path, _ in self._leaves]

    @property
    def leaves(self) -> list[tuple[tuple[str, ...], tuple[int, ...]]]:
        """``(key_path, shape)`` of each leaf in output order."""
        return list(self._leaves)

    def _check_extra_keys(self, node: Mapping, tree: dict[str, Any], prefix: tuple[str, ...]) -> None:
        extra = sorted(str(k) for k in node if k not in tree)
        if extra:
            where = KEY_SEPARATOR.join(prefix) or "<root>"
            raise ValueError(
                f"observation has unexpected key(s) {extra} at {where!r}; expected {sorted(tree)} "
                "(pass strict=False to ignore extra keys)"
            )
        for key, sub in tree.items():
            if sub is not None and isinstance(node[key], Mapping):
                self._check_extra_keys(node[key], sub, prefix + (key,))

    def _get(self, observation: Mapping, path: tuple[str, ...]) -> Any:
        node: Any = observation
        for depth, key in enumerate(path):
            if not isinstance(node, Mapping):
                raise ValueError(
                    f"observation entry {KEY_SEPARATOR.join(path[:depth])!r} should be a dict holding "
                    f"{key!r}, got {type(node).__name__}"
                )
            if key not in node:
                raise KeyError(
                    f"observation is missing key {KEY_SEPARATOR.join(path)!r} "
                    f"(found {sorted(str(k) for k in node)} at {KEY_SEPARATOR.join(path[:depth]) or '<root>'!r}; "
                    f"adapter expects {self.keys})"
                )
            node = node[key]
        return node

    def __call__(self, observation: Mapping) -> Array:
        if not isinstance(observation, Mapping):
            raise TypeError(f"DictFlattenAdapter expects a dict observation, got {type(observation).__name__}")
        raw = [self._get(observation, path) for path, _ in self._leaves]
        if self._strict:
            self._check_extra_keys(observation, self._tree, ())
        use_torch = any(isinstance(v, torch.Tensor) for v in raw)
        device = next((v.device for v in raw if isinstance(v, torch.Tensor)), None)
        parts: list[Array] = []
        batch: tuple[int, ...] | None = None
        for (path, shape), value in zip(self._leaves, raw):
            arr = torch.as_tensor(value, dtype=torch.float32, device=device) if use_torch else _as_float32(value)
            lead = arr.ndim - len(shape)
            if lead < 0 or tuple(arr.shape[lead:]) != shape:
                raise ValueError(
                    f"observation leaf {KEY_SEPARATOR.join(path)!r} has shape {tuple(arr.shape)}; expected "
                    f"(..., {', '.join(map(str, shape))}) i.e. trailing shape {shape}"
                )
            leaf_batch = tuple(arr.shape[:lead])
            if batch is None:
                batch = leaf_batch
            elif leaf_batch != batch:
                raise ValueError(
                    f"observation leaves disagree on batch shape: {self.keys[0]!r} has {batch}, "
                    f"{KEY_SEPARATOR.join(path)!r} has {leaf_batch}"
                )
            parts.append(arr.reshape(*leaf_batch, -1))
        if use_torch:
            return torch.cat(parts, dim=-1)  # type: ignore[arg-type]
        return np.concatenate(parts, axis=-1)

    def unflatten(self, flat: Array) -> dict[str, Any]:
        """Inverse of ``__call__``: a nested dict of float32 leaves from ``(..., flat_dim)`` vectors."""
        if flat.shape[-1] != self.flat_dim:
            raise ValueError(f"expected (..., {self.flat_dim}) flat observations, got shape {tuple(flat.shape)}")
        batch = tuple(flat.shape[:-1])
        out: dict[str, Any] = {}
        start = 0
        for (path, shape), size in zip(self._leaves, self._sizes):
            piece = flat[..., start : start + size].reshape(*batch, *shape)
            start += size
            node = out
            for key in path[:-1]:
                node = node.setdefault(key, {})
            node[path[-1]] = piece
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "type": self.type_name,
            "flat_dim": self.flat_dim,
            "strict": self._strict,
            "leaves": [{"key": list(path), "shape": list(shape)} for path, shape in self._leaves],
        }


_ADAPTERS: dict[str, type[ObservationAdapter]] = {
    IdentityAdapter.type_name: IdentityAdapter,
    DictFlattenAdapter.type_name: DictFlattenAdapter,
}


def adapter_from_json(description: Mapping[str, Any]) -> ObservationAdapter:
    """Rebuild an adapter from ``adapter.to_json()`` (also accepts ``EpisodeDataset.adapter``)."""
    if not isinstance(description, Mapping) or "type" not in description:
        raise ValueError(f"an adapter description is a dict with a 'type' key, got {description!r}")
    kind = description["type"]
    if kind not in _ADAPTERS:
        raise ValueError(f"unknown observation adapter type {kind!r}; known: {sorted(_ADAPTERS)}")
    if kind == IdentityAdapter.type_name:
        adapter: ObservationAdapter = IdentityAdapter(description.get("flat_dim"))
    else:
        if "leaves" not in description:
            raise KeyError(f"dict_flatten adapter description lacks 'leaves': {dict(description)!r}")
        try:
            leaves = [(leaf["key"], leaf["shape"]) for leaf in description["leaves"]]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"each dict_flatten leaf needs 'key' and 'shape': {description['leaves']!r}") from exc
        adapter = DictFlattenAdapter(leaves, strict=bool(description.get("strict", True)))
    stated = description.get("flat_dim")
    if stated is not None and adapter.flat_dim != stated:
        raise ValueError(f"adapter description says flat_dim={stated} but its leaves give {adapter.flat_dim}")
    return adapter


def adapter_for_space(space: gym.Space) -> ObservationAdapter:
    """The adapter for an observation space: identity for a 1-D ``Box``, dict flattening for a ``Dict`` of Boxes."""
    if isinstance(space, gym.spaces.Dict):
        return DictFlattenAdapter.from_space(space)
    if isinstance(space, gym.spaces.Box):
        if len(space.shape) != 1:
            raise ValueError(f"only 1-D Box observations are supported, got Box of shape {space.shape}")
        return IdentityAdapter(space.shape[0])
    raise ValueError(f"no observation adapter for {type(space).__name__} spaces (supported: 1-D Box, Dict of Box)")
