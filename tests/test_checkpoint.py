"""Checkpoint directory: exact round trip, optimiser resume, and clear errors for every kind of damage."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.checkpoint import (
    CONFIG_FILE,
    FORMAT_VERSION,
    MODEL_FILE,
    OPTIMIZER_FILE,
    CheckpointError,
    CheckpointMetadata,
    DatasetRecord,
    load_checkpoint,
    read_metadata,
    save_checkpoint,
)
from yoeo_policies.config import YOEOConfig
from yoeo_policies.spaces import spaces_equal


def small_learner(obs_dim: int = 6, act_dim: int = 2, seed: int = 0) -> YOEOLearner:
    config = YOEOConfig(seed=seed)
    config.value.hidden = config.action_value.hidden = config.actor.hidden = (16, 16)
    config.value.feature_dim, config.value.num_cosines = 8, 8
    config.value.ensemble_size, config.action_value.ensemble_size = 3, 2
    torch.manual_seed(seed)
    return YOEOLearner(obs_dim, act_dim, config)


def metadata() -> CheckpointMetadata:
    return CheckpointMetadata(
        env_id="Hopper-v5",
        observation_space=gym.spaces.Box(-np.inf, np.inf, (6,), np.float64),
        action_space=gym.spaces.Box(np.array([-1.0, 0.0], np.float32), np.array([1.0, 3.0], np.float32)),
        dataset=DatasetRecord("toy-v0", "ab" * 32, 1234, {"format": "d4rl_hdf5", "path": "/nowhere.hdf5"}),
        training={"stage1_steps": 10, "stage2_steps": 20},
        extra={"note": "test"},
    )


@pytest.fixture()
def saved(tmp_path: Path) -> tuple[YOEOLearner, Path]:
    learner = small_learner()
    return learner, save_checkpoint(tmp_path / "ckpt", learner, metadata())


def test_round_trip_is_bit_exact_and_pickle_free(saved: tuple[YOEOLearner, Path]) -> None:
    learner, directory = saved
    assert sorted(p.name for p in directory.iterdir()) == [CONFIG_FILE, MODEL_FILE]
    assert not [p for p in directory.parent.iterdir() if p.name.startswith(".")]  # no staging leftovers
    tensors = load_file(directory / MODEL_FILE)  # plain safetensors
    assert {k.split(".")[0] for k in tensors} == {"value", "value_target", "q", "actor"}

    loaded, meta = load_checkpoint(directory)
    for name in ("value", "value_target", "q", "actor"):
        ours, theirs = getattr(learner, name).state_dict(), getattr(loaded, name).state_dict()
        assert ours.keys() == theirs.keys()
        for key in ours:
            assert torch.equal(ours[key], theirs[key]), f"{name}.{key}"
    assert loaded.config == learner.config and (loaded.obs_dim, loaded.act_dim) == (6, 2)
    expected = metadata()
    assert meta.env_id == expected.env_id and meta.dataset == expected.dataset
    assert spaces_equal(meta.observation_space, expected.observation_space)
    assert spaces_equal(meta.action_space, expected.action_space)
    assert meta.training == expected.training and meta.extra == expected.extra
    assert meta.adapter == {"type": "identity"}
    assert {"torch", "numpy", "gymnasium", "yoeo_policies"} <= set(meta.versions)
    assert read_metadata(directory).dataset == expected.dataset
    config = json.loads((directory / CONFIG_FILE).read_text())
    assert config["format"]["version"] == FORMAT_VERSION and config["files"][MODEL_FILE]["sha256"]


def test_metadata_may_be_a_plain_dict_as_the_trainer_passes(tmp_path: Path) -> None:
    learner = small_learner()
    space = gym.spaces.Box(-1, 1, (2,), np.float32)
    save_checkpoint(tmp_path / "c", learner, {
        "env_id": "X-v0", "observation_space": None, "action_space": space, "adapter": {"type": "identity"},
        "dataset": {"id": "d", "sha256": "0" * 64, "num_transitions": 3, "source": None},
        "training": {"stage1_steps": 1},
    })
    meta = read_metadata(tmp_path / "c")
    assert meta.observation_space is None and spaces_equal(meta.action_space, space)
    assert meta.dataset == DatasetRecord("d", "0" * 64, 3, None)
    with pytest.raises(ValueError, match="unknown checkpoint metadata key"):
        save_checkpoint(tmp_path / "d", learner, {"env": "typo"})


def test_optimizer_state_resumes_identically(tmp_path: Path) -> None:
    learner = small_learner()
    obs = torch.randn(32, 6)

    def actor_step(l: YOEOLearner) -> None:
        optimizer = l.optimizers["actor"]
        optimizer.zero_grad()
        l.actor_loss(obs).backward()
        optimizer.step()

    actor_step(learner)
    save_checkpoint(tmp_path / "c", learner, metadata(), include_optimizer=True)
    assert (tmp_path / "c" / OPTIMIZER_FILE).is_file()
    resumed, _ = load_checkpoint(tmp_path / "c", load_optimizer=True)
    for l in (learner, resumed):
        actor_step(l)
    for a, b in zip(learner.actor.parameters(), resumed.actor.parameters()):
        assert torch.equal(a, b)
    assert resumed.optimizers["q"].param_groups[0]["weight_decay"] == learner.optimizers["q"].param_groups[0][
        "weight_decay"]
    with pytest.raises(CheckpointError, match="optimizer.safetensors is missing|records no checksum"):
        load_checkpoint(save_checkpoint(tmp_path / "no_opt", learner, metadata()), load_optimizer=True)


def test_overwrite_replaces_a_checkpoint_but_not_other_directories(tmp_path: Path) -> None:
    first, second = small_learner(seed=0), small_learner(seed=1)
    save_checkpoint(tmp_path / "c", first, metadata())
    save_checkpoint(tmp_path / "c", second, metadata())
    loaded, _ = load_checkpoint(tmp_path / "c")
    assert torch.equal(loaded.actor.net.layers[0].weight, second.actor.net.layers[0].weight)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(CheckpointError, match="not a yoeo-policies checkpoint"):
        save_checkpoint(tmp_path / "mine", first, metadata())
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def _edit_config(directory: Path, edit) -> None:
    path = directory / CONFIG_FILE
    config = json.loads(path.read_text())
    edit(config)
    path.write_text(json.dumps(config))


def flip_byte(directory: Path) -> None:
    path = directory / MODEL_FILE
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def truncate(directory: Path) -> None:
    path = directory / MODEL_FILE
    path.write_bytes(path.read_bytes()[:-100])


DAMAGE = {
    "flipped byte": (flip_byte, r"sha256 .* records .*corrupted or altered"),
    "truncated": (truncate, r"bytes, config.json records .*truncated"),
    "model deleted": (lambda d: (d / MODEL_FILE).unlink(), r"model.safetensors is missing"),
    "config deleted": (lambda d: (d / CONFIG_FILE).unlink(), r"config.json is missing"),
    "directory deleted": (shutil.rmtree, r"no checkpoint directory"),
    "config not json": (lambda d: (d / CONFIG_FILE).write_text("{oops"), r"not valid JSON"),
    "newer format": (lambda d: _edit_config(d, lambda c: c["format"].update(version=FORMAT_VERSION + 1)),
                     r"format version 2; .* reads version 1"),
    "other format": (lambda d: _edit_config(d, lambda c: c["format"].update(name="something-else")),
                     r"not a yoeo-policies-checkpoint config"),
    "shape mismatch": (lambda d: _edit_config(d, lambda c: c["dims"].update(obs_dim=7)),
                       r"does not match the networks .*shape mismatch .*file \(3, 6, 16\) vs model \(3, 7, 16\)"),
    "bad yoeo config": (lambda d: _edit_config(d, lambda c: c["yoeo_config"].update(bogus=1)),
                        r"invalid configuration: unknown YOEOConfig field"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_checkpoints_raise_clear_errors(saved: tuple[YOEOLearner, Path], damage: str) -> None:
    _, directory = saved
    apply, message = DAMAGE[damage]
    apply(directory)
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(directory)


def test_tensor_file_swapped_with_a_consistent_checksum_is_still_checked_for_shapes(tmp_path: Path) -> None:
    small, big = small_learner(obs_dim=6), small_learner(obs_dim=9)
    save_checkpoint(tmp_path / "a", small, metadata())
    save_checkpoint(tmp_path / "b", big, metadata())
    os.replace(tmp_path / "b" / MODEL_FILE, tmp_path / "a" / MODEL_FILE)
    b_files = json.loads((tmp_path / "b" / CONFIG_FILE).read_text())["files"]
    _edit_config(tmp_path / "a", lambda c: c.update(files=b_files))
    with pytest.raises(CheckpointError, match=r"shape mismatch .*value\.state_embedding\.layers\.0\.weight"):
        load_checkpoint(tmp_path / "a")
