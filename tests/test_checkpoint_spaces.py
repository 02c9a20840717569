"""JSON round trip of gymnasium spaces."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from yoeo_policies.spaces import space_from_json, space_to_json, spaces_equal

SPACES = [
    gym.spaces.Box(-np.inf, np.inf, (17,), np.float64),
    gym.spaces.Box(np.array([-1.0, 0.1, -np.inf], np.float32), np.array([2.5, 1 / 3, 7.0], np.float32)),
    gym.spaces.Box(0, 255, (2, 3), np.uint8),
    gym.spaces.Box(np.float32(-0.3), np.float32(0.7), (4,), np.float32),
    gym.spaces.Discrete(7, start=-2),
    gym.spaces.MultiBinary(5),
    gym.spaces.MultiDiscrete([3, 4, 5]),
    gym.spaces.Tuple([gym.spaces.Discrete(2), gym.spaces.Box(-1, 1, (2,))]),
    gym.spaces.Dict([
        ("observation", gym.spaces.Box(-np.inf, np.inf, (59,), np.float64)),
        ("desired_goal", gym.spaces.Dict({"kettle": gym.spaces.Box(-1, 1, (7,), np.float64),
                                          "microwave": gym.spaces.Box(-1, 1, (1,), np.float64)})),
        ("achieved_goal", gym.spaces.Dict({"kettle": gym.spaces.Box(-1, 1, (7,), np.float64)})),
    ]),
]


@pytest.mark.parametrize("space", SPACES, ids=lambda s: type(s).__name__)
def test_space_round_trip_is_exact(space: gym.Space) -> None:
    text = json.dumps(space_to_json(space), allow_nan=False)  # strict JSON: no Infinity literals
    back = space_from_json(json.loads(text))
    assert type(back) is type(space)
    assert back == space
    assert spaces_equal(back, space)
    if isinstance(space, gym.spaces.Box):
        assert back.dtype == space.dtype and back.shape == space.shape
        assert np.array_equal(back.low, space.low) and np.array_equal(back.high, space.high)
    if isinstance(space, gym.spaces.Dict):
        assert list(back.spaces) == list(space.spaces)  # key order kept (observation first here)


def test_spaces_equal_sees_bit_differences_and_bad_input_is_refused() -> None:
    a = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    b = gym.spaces.Box(-1.0, np.nextafter(np.float32(1.0), np.float32(2.0)), (3,), np.float32)
    assert a == b  # gymnasium's own equality is allclose
    assert not spaces_equal(a, b)
    with pytest.raises(ValueError, match="unknown space type"):
        space_from_json({"type": "Graph"})
    with pytest.raises(ValueError, match="malformed Box"):
        space_from_json({"type": "Box", "shape": [2]})
    with pytest.raises(ValueError, match="expected a list of 2"):
        space_from_json({"type": "Box", "shape": [2], "dtype": "float32", "low": [0.0], "high": [1.0, 1.0]})
    with pytest.raises(TypeError, match="cannot serialise"):
        space_to_json(gym.spaces.Text(5))
