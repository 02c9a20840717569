"""JSON (de)serialisation of gymnasium spaces with an exact round trip.

Supported: ``Box`` (low/high element by element, shape, dtype), ``Discrete``, ``MultiBinary``, ``MultiDiscrete``,
and ``Dict`` / ``Tuple`` nesting them. Dict keys keep their order. Non-finite bounds are written as the strings
``"inf"``, ``"-inf"`` and ``"nan"`` so the JSON stays strict (no ``Infinity`` literals). Every float is written with
Python's shortest round-tripping repr of its float64 value, which is exact for float16/32/64 bounds.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

_NON_FINITE = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}


def _encode_number(x: Any) -> int | float | str:
    if isinstance(x, (np.integer, int)):
        return int(x)
    value = float(x)
    if math.isfinite(value):
        return value
    return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")


def _decode_number(x: Any) -> int | float:
    if isinstance(x, str):
        if x not in _NON_FINITE:
            raise ValueError(f"space bound {x!r} is neither a number nor one of {sorted(_NON_FINITE)}")
        return _NON_FINITE[x]
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ValueError(f"space bound {x!r} is not a number")
    return x


def _encode_array(arr: np.ndarray) -> list[int | float | str]:
    return [_encode_number(x) for x in np.asarray(arr).reshape(-1)]


def _decode_array(values: list[Any], shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    if not isinstance(values, list) or len(values) != math.prod(shape):
        raise ValueError(f"expected a list of {math.prod(shape)} values for shape {shape}, got {values!r:.80}")
    return np.array([_decode_number(v) for v in values], dtype=dtype).reshape(shape)


def space_to_json(space: gym.Space) -> dict[str, Any]:
    """JSON-ready description of ``space``; :func:`space_from_json` rebuilds an identical space."""
    if isinstance(space, gym.spaces.Box):
        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": np.dtype(space.dtype).name,
            "low": _encode_array(space.low),
            "high": _encode_array(space.high),
        }
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start), "dtype": np.dtype(space.dtype).name}
    if isinstance(space, gym.spaces.MultiBinary):
        return {"type": "MultiBinary", "n": [int(n) for n in np.atleast_1d(space.n)]}
    if isinstance(space, gym.spaces.MultiDiscrete):
        return {
            "type": "MultiDiscrete",
            "shape": list(space.shape),
            "dtype": np.dtype(space.dtype).name,
            "nvec": _encode_array(space.nvec),
            "start": _encode_array(space.start),
        }
    if isinstance(space, gym.spaces.Dict):
        return {"type": "Dict", "spaces": [[str(key), space_to_json(sub)] for key, sub in space.spaces.items()]}
    if isinstance(space, gym.spaces.Tuple):
        return {"type": "Tuple", "spaces": [space_to_json(sub) for sub in space.spaces]}
    raise TypeError(
        f"cannot serialise a {type(space).__name__} space; supported: Box, Discrete, MultiBinary, MultiDiscrete, "
        "Dict, Tuple"
    )


def space_from_json(data: dict[str, Any]) -> gym.Space:
    """Inverse of :func:`space_to_json`; raises ``ValueError`` on a malformed description."""
    if not isinstance(data, dict) or "type" not in data:
        raise ValueError(f"a space description is a dict with a 'type' key, got {data!r:.80}")
    kind = data["type"]
    try:
        if kind == "Box":
            shape, dtype = tuple(int(s) for s in data["shape"]), np.dtype(data["dtype"])
            low = _decode_array(data["low"], shape, dtype)
            high = _decode_array(data["high"], shape, dtype)
            return gym.spaces.Box(low=low, high=high, shape=shape, dtype=dtype)
        if kind == "Discrete":
            return gym.spaces.Discrete(int(data["n"]), start=int(data.get("start", 0)),
                                       dtype=np.dtype(data.get("dtype", "int64")))
        if kind == "MultiBinary":
            n = [int(v) for v in data["n"]]
            return gym.spaces.MultiBinary(n[0] if len(n) == 1 else n)
        if kind == "MultiDiscrete":
            shape, dtype = tuple(int(s) for s in data["shape"]), np.dtype(data["dtype"])
            return gym.spaces.MultiDiscrete(_decode_array(data["nvec"], shape, dtype), dtype=dtype,
                                            start=_decode_array(data["start"], shape, dtype))
        if kind == "Dict":
            return gym.spaces.Dict([(str(key), space_from_json(sub)) for key, sub in data["spaces"]])
        if kind == "Tuple":
            return gym.spaces.Tuple([space_from_json(sub) for sub in data["spaces"]])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"malformed {kind} space description {data!r:.200}: {exc}") from exc
    raise ValueError(f"unknown space type {kind!r}; known: Box, Discrete, MultiBinary, MultiDiscrete, Dict, Tuple")


def spaces_equal(a: gym.Space, b: gym.Space) -> bool:
    """Exact equality: same structure, key order, dtypes, shapes and bit-identical bounds (NaN equals NaN)."""
    return space_to_json(a) == space_to_json(b)
