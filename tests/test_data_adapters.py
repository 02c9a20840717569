"""Observation adapters: Dict flattening order, batching, numpy/torch, JSON round trip and errors."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from yoeo_policies.data import DictFlattenAdapter, IdentityAdapter, adapter_for_space, adapter_from_json


def kitchen_like_space() -> spaces.Dict:
    """The shape of FrankaKitchen-v1's observation space (a few tasks), keys deliberately unsorted."""
    goal = {"microwave": spaces.Box(-np.inf, np.inf, (1,)), "kettle": spaces.Box(-np.inf, np.inf, (7,))}
    return spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, (59,)),
            "desired_goal": spaces.Dict(dict(goal)),
            "achieved_goal": spaces.Dict(dict(goal)),
            "scalar": spaces.Box(-1.0, 1.0, ()),
        },
        seed=0,
    )


def test_flatten_matches_gymnasium_and_documented_order() -> None:
    space = kitchen_like_space()
    adapter = adapter_for_space(space)
    assert isinstance(adapter, DictFlattenAdapter)
    assert adapter.keys == [
        "achieved_goal/kettle",
        "achieved_goal/microwave",
        "desired_goal/kettle",
        "desired_goal/microwave",
        "observation",
        "scalar",
    ]
    assert adapter.flat_dim == 59 + 2 * 8 + 1
    sample = space.sample()
    flat = adapter(sample)
    assert flat.dtype == np.float32 and flat.shape == (adapter.flat_dim,)
    np.testing.assert_allclose(flat, gym.spaces.flatten(space, sample).astype(np.float32))
    np.testing.assert_array_equal(flat[:7], sample["achieved_goal"]["kettle"])


def test_batched_numpy_and_torch_and_unflatten_round_trip() -> None:
    space = kitchen_like_space()
    adapter = adapter_for_space(space)
    samples = [space.sample() for _ in range(6)]
    single = np.stack([adapter(s) for s in samples])
    batched_obs = {
        "observation": np.stack([s["observation"] for s in samples]).reshape(2, 3, 59),
        "scalar": np.stack([s["scalar"] for s in samples]).reshape(2, 3),
        **{
            goal: {k: np.stack([s[goal][k] for s in samples]).reshape(2, 3, -1) for k in ("kettle", "microwave")}
            for goal in ("achieved_goal", "desired_goal")
        },
    }
    batched = adapter(batched_obs)
    assert batched.shape == (2, 3, adapter.flat_dim)
    np.testing.assert_array_equal(batched.reshape(6, -1), single)

    torch_obs = {
        "observation": torch.as_tensor(batched_obs["observation"], dtype=torch.float64),
        "scalar": batched_obs["scalar"],  # numpy leaves are converted alongside torch ones
        "achieved_goal": {k: torch.as_tensor(v) for k, v in batched_obs["achieved_goal"].items()},
        "desired_goal": batched_obs["desired_goal"],
    }
    out = adapter(torch_obs)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    np.testing.assert_array_equal(out.numpy(), batched)

    back = adapter.unflatten(batched)
    np.testing.assert_array_equal(back["achieved_goal"]["kettle"], batched_obs["achieved_goal"]["kettle"])
    np.testing.assert_array_equal(back["scalar"], batched_obs["scalar"])
    np.testing.assert_array_equal(adapter(back), batched)


def test_json_round_trip() -> None:
    adapter = adapter_for_space(kitchen_like_space())
    text = json.dumps(adapter.to_json())
    rebuilt = adapter_from_json(json.loads(text))
    assert rebuilt == adapter and rebuilt.keys == adapter.keys
    ident = adapter_for_space(spaces.Box(-1, 1, (11,)))
    assert isinstance(ident, IdentityAdapter) and ident.flat_dim == 11
    assert adapter_from_json(ident.to_json()) == ident
    assert adapter_from_json({"type": "identity"}).flat_dim is None  # EpisodeDataset's default description


def test_identity_adapter() -> None:
    adapter = IdentityAdapter(3)
    out = adapter(np.arange(6, dtype=np.float64).reshape(2, 3))
    assert out.dtype == np.float32 and out.shape == (2, 3)
    assert adapter(torch.zeros(4, 3, dtype=torch.float64)).dtype == torch.float32
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\), got shape \(2, 4\)"):
        adapter(np.zeros((2, 4)))
    with pytest.raises(TypeError, match="DictFlattenAdapter"):
        adapter({"observation": np.zeros(3)})


def test_clear_errors() -> None:
    space = kitchen_like_space()
    adapter = adapter_for_space(space)
    sample = space.sample()

    missing = {k: v for k, v in sample.items() if k != "observation"}
    with pytest.raises(KeyError, match="missing key 'observation'"):
        adapter(missing)
    nested_missing = dict(sample, achieved_goal={"kettle": sample["achieved_goal"]["kettle"]})
    with pytest.raises(KeyError, match="missing key 'achieved_goal/microwave'"):
        adapter(nested_missing)
    with pytest.raises(ValueError, match="'observation' has shape \\(58,\\)"):
        adapter(dict(sample, observation=np.zeros(58)))
    with pytest.raises(ValueError, match="disagree on batch shape"):
        adapter(dict(sample, observation=np.zeros((2, 59))))
    with pytest.raises(ValueError, match="unexpected key"):
        adapter(dict(sample, extra=np.zeros(2)))
    lenient = DictFlattenAdapter(adapter.leaves, strict=False)
    np.testing.assert_array_equal(lenient(dict(sample, extra=np.zeros(2))), adapter(sample))

    with pytest.raises(ValueError, match="Discrete space at key 'mode'"):
        adapter_for_space(spaces.Dict({"mode": spaces.Discrete(3), "x": spaces.Box(0, 1, (2,))}))
    with pytest.raises(ValueError, match="1-D Box"):
        adapter_for_space(spaces.Box(0, 1, (2, 3)))
    with pytest.raises(ValueError, match="unknown observation adapter type 'pixels'"):
        adapter_from_json({"type": "pixels"})
    with pytest.raises(ValueError, match="flat_dim=5"):
        adapter_from_json({**adapter.to_json(), "flat_dim": 5})
