"""D4RL HDF5 parsing and Minari loading / writing on small files made in the tests."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

from yoeo_policies.data import (
    DatasetUnavailableError,
    adapter_for_space,
    from_arrays,
    load_d4rl_hdf5,
    load_minari,
    write_minari_dataset,
)

# 14 rows: a terminal episode (rows 0-3), a timeout episode (4-8), a 1-row timeout piece (9), a trailing piece (10-13).
ROWS = 14
TERMINALS = [3]
TIMEOUTS = [8, 9]


def write_d4rl(path: Path, *, timeouts: bool = True, next_obs: bool = False, **overrides: np.ndarray) -> Path:
    rows = np.arange(ROWS, dtype=np.float32)
    arrays = {
        "observations": np.stack([rows, -rows], axis=1),
        "actions": rows[:, None] * 10,
        "rewards": rows * 0.5,
        "terminals": np.isin(np.arange(ROWS), TERMINALS),
    }
    if timeouts:
        arrays["timeouts"] = np.isin(np.arange(ROWS), TIMEOUTS)
    if next_obs:
        arrays["next_observations"] = arrays["observations"] + 1000
    arrays.update(overrides)
    with h5py.File(path, "w") as handle:
        for key, value in arrays.items():
            handle[key] = value
        handle["infos/qpos"] = np.zeros((ROWS, 3))  # extra groups are ignored
    return path


def test_d4rl_split_and_final_observations(tmp_path: Path) -> None:
    ds = load_d4rl_hdf5(write_d4rl(tmp_path / "hopper-medium-v2.hdf5"), env_id="Hopper-v5", ref_max_score=3234.3)
    assert ds.dataset_id == "hopper-medium-v2" and ds.env_id == "Hopper-v5" and ds.ref_max_score == 3234.3
    assert [len(ep) for ep in ds] == [4, 4, 3]  # the 1-row timeout piece has no transition and is dropped
    term, timeout, trailing = ds.episodes

    assert term.terminal and not term.truncations.any()
    np.testing.assert_array_equal(term.actions[:, 0], [0, 10, 20, 30])  # the terminal's last action is kept
    np.testing.assert_array_equal(term.observations[:, 0], [0, 1, 2, 3, 3])  # final = copy of the last row

    assert not timeout.terminal and timeout.truncations[-1]
    np.testing.assert_array_equal(timeout.observations[:, 0], [4, 5, 6, 7, 8])  # row 8 is the final observation
    np.testing.assert_array_equal(timeout.actions[:, 0], [40, 50, 60, 70])  # row 8's action is dropped
    np.testing.assert_allclose(timeout.rewards, [2.0, 2.5, 3.0, 3.5])

    assert not trailing.terminations.any() and not trailing.truncations.any()  # unfinished
    np.testing.assert_array_equal(trailing.observations[:, 0], [10, 11, 12, 13])

    assert ds.metadata["dropped_one_state_pieces"] == 1 and ds.metadata["has_timeouts"] is True
    assert ds.adapter == {"type": "identity", "flat_dim": 2}

    zeros = load_d4rl_hdf5(tmp_path / "hopper-medium-v2.hdf5", terminal_next_observation="zeros")
    np.testing.assert_array_equal(zeros.episodes[0].observations[-1], [0.0, 0.0])


def test_d4rl_next_observations_keep_every_row(tmp_path: Path) -> None:
    ds = load_d4rl_hdf5(write_d4rl(tmp_path / "d.hdf5", next_obs=True))
    assert [len(ep) for ep in ds] == [4, 5, 1, 4]
    np.testing.assert_array_equal(ds.episodes[1].observations[:, 0], [4, 5, 6, 7, 8, 1008])
    np.testing.assert_array_equal(ds.episodes[0].observations[-1], [1003, -3 + 1000])
    assert ds.metadata["used_next_observations"] is True


def test_d4rl_without_timeouts_splits_at_terminals_only(tmp_path: Path) -> None:
    ds = load_d4rl_hdf5(write_d4rl(tmp_path / "v0.hdf5", timeouts=False))
    assert [len(ep) for ep in ds] == [4, 9]  # rows 4..13 are one unfinished piece losing its last action
    assert not ds.episodes[1].truncations.any()
    assert ds.metadata["has_timeouts"] is False and "no timeouts" in ds.metadata["split_rule"]


def test_d4rl_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="D4RL HDF5 file not found"):
        load_d4rl_hdf5(tmp_path / "absent.hdf5")
    with h5py.File(tmp_path / "no_rewards.hdf5", "w") as handle:
        handle["observations"] = np.zeros((3, 2))
        handle["actions"] = np.zeros((3, 1))
        handle["terminals"] = np.zeros(3, bool)
    with pytest.raises(KeyError, match=r"lacks required key\(s\) \['rewards'\]"):
        load_d4rl_hdf5(tmp_path / "no_rewards.hdf5")
    bad = write_d4rl(tmp_path / "bad.hdf5", rewards=np.zeros(ROWS - 1))
    with pytest.raises(ValueError, match="inconsistent lengths.*'rewards': 13"):
        load_d4rl_hdf5(bad)
    (tmp_path / "text.hdf5").write_text("not hdf5")
    with pytest.raises(ValueError, match="not a readable HDF5 file"):
        load_d4rl_hdf5(tmp_path / "text.hdf5")
    with pytest.raises(ValueError, match="terminal_next_observation"):
        load_d4rl_hdf5(tmp_path / "bad.hdf5", terminal_next_observation="nan")


@pytest.fixture
def minari_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def small_dataset(env_id: str | None = None):
    rng = np.random.default_rng(0)
    lengths, flags = [5, 3, 4], [(True, False), (False, True), (False, False)]
    return from_arrays(
        [rng.normal(size=(t + 1, 11)).astype(np.float32) for t in lengths],
        [rng.uniform(-1, 1, size=(t, 3)).astype(np.float32) for t in lengths],
        [rng.normal(size=t) for t in lengths],
        [np.eye(1, t, t - 1, dtype=bool)[0] & term for t, (term, _) in zip(lengths, flags)],
        [np.eye(1, t, t - 1, dtype=bool)[0] & trunc for t, (_, trunc) in zip(lengths, flags)],
        env_id=env_id,
        dataset_id="test",
        ref_min_score=-1.5,
        ref_max_score=10.0,
        metadata={"source": "test", "policy": "random"},
    )


@pytest.mark.parametrize("env_id", [None, "Hopper-v5"])
def test_minari_round_trip(minari_root: Path, env_id: str | None) -> None:
    original = small_dataset(env_id)
    written = write_minari_dataset(original, "yoeo/roundtrip-v0")
    assert (minari_root / "yoeo" / "roundtrip-v0" / "data").is_dir()
    for source in ("yoeo/roundtrip-v0", written):
        loaded = load_minari(source)
        assert loaded.sha256() == original.sha256()
        assert loaded.dataset_id == "yoeo/roundtrip-v0" and loaded.env_id == env_id
        assert (loaded.ref_min_score, loaded.ref_max_score) == (-1.5, 10.0)
        assert loaded.adapter == original.adapter
        assert loaded.metadata["policy"] == "random" and loaded.metadata["loaded_from"]["format"] == "minari"
        assert [ep.terminal for ep in loaded] == [True, False, False]
        assert loaded.episodes[1].truncations[-1] and not loaded.episodes[2].truncations.any()
    if env_id is not None:
        assert written.env_spec.id == env_id

    with pytest.raises(FileExistsError, match="already exists"):
        write_minari_dataset(original, "yoeo/roundtrip-v0")
    write_minari_dataset(small_dataset(), "yoeo/roundtrip-v0", overwrite=True)
    with pytest.raises(ValueError, match="malformed"):
        write_minari_dataset(original, "no version")


def test_minari_dict_observations_are_flattened(minari_root: Path) -> None:
    import minari
    from minari.data_collector import EpisodeBuffer

    obs_space = gym.spaces.Dict(
        {
            "observation": gym.spaces.Box(-np.inf, np.inf, (4,), np.float32),
            "achieved_goal": gym.spaces.Dict({"kettle": gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)}),
            "desired_goal": gym.spaces.Dict({"kettle": gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)}),
        },
        seed=0,
    )
    act_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    samples = [obs_space.sample() for _ in range(4)]
    stacked = {
        "observation": np.stack([s["observation"] for s in samples]),
        "achieved_goal": {"kettle": np.stack([s["achieved_goal"]["kettle"] for s in samples])},
        "desired_goal": {"kettle": np.stack([s["desired_goal"]["kettle"] for s in samples])},
    }
    buffer = EpisodeBuffer(
        observations=stacked,
        actions=np.zeros((3, 2), np.float32),
        rewards=np.array([1.0, 0.0, 2.0]),
        terminations=np.array([False, False, True]),
        truncations=np.zeros(3, bool),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # Minari warns about every optional field left empty
        minari.create_dataset_from_buffers(
            "test/kitchen-like-v1", [buffer], action_space=act_space, observation_space=obs_space
        )
    ds = load_minari("test/kitchen-like-v1")
    adapter = adapter_for_space(obs_space)
    assert ds.adapter == adapter.to_json() and ds.obs_dim == 8 and ds.env_id is None
    expected = np.stack([gym.spaces.flatten(obs_space, s) for s in samples]).astype(np.float32)
    np.testing.assert_array_equal(ds.episodes[0].observations, expected)
    assert ds.ref_min_score is None and ds.episodes[0].terminal


def test_minari_missing_and_download_failure(minari_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import minari

    with pytest.raises(DatasetUnavailableError, match="'mujoco/hopper/medium-v0' is not stored locally.*download=True"):
        load_minari("mujoco/hopper/medium-v0")

    def offline(dataset_id: str, force_download: bool = False) -> None:
        raise ConnectionError("Name or service not known")

    monkeypatch.setattr(minari, "download_dataset", offline)
    with pytest.raises(DatasetUnavailableError, match="could not download.*'mujoco/hopper/medium-v0'.*no network"):
        load_minari("mujoco/hopper/medium-v0", download=True)
    assert issubclass(DatasetUnavailableError, FileNotFoundError)
    assert os.environ["MINARI_DATASETS_PATH"] == str(minari_root)
    with pytest.raises(TypeError, match="MinariDataset or an id"):
        load_minari(42)
