"""Locomotion task definitions against the Gymnasium envs on MuJoCo C (no Warp): resets bit for bit,
formulas exactly, registry errors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from evaluation.reference import D4RL_REFERENCES
from evaluation.tasks import TASKS, UnknownTaskError, get_task, resolve_task_id
from evaluation.tasks.base import Sim

LOCOMOTION = ["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"]


@pytest.mark.parametrize("task_id", LOCOMOTION)
def test_reset_matches_gymnasium_bit_for_bit(task_id: str) -> None:
    task = get_task(task_id)
    env = gym.make(task_id)
    for seed in (0, 1, 7, 2**31 + 5):
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        sample = task.reset_model(rng)
        assert sample.qpos.dtype == np.float64 and sample.qvel.dtype == np.float64
        np.testing.assert_array_equal(sample.qpos, env.unwrapped.data.qpos)
        np.testing.assert_array_equal(sample.qvel, env.unwrapped.data.qvel)
        # unseeded resets continue the episode's generator, as env.reset() does
        for _ in range(2):
            env.reset()
            again = task.reset_model(rng)
            np.testing.assert_array_equal(again.qpos, env.unwrapped.data.qpos)
            np.testing.assert_array_equal(again.qvel, env.unwrapped.data.qvel)


@pytest.mark.parametrize("task_id", LOCOMOTION)
def test_formulas_match_gymnasium_exactly(task_id: str) -> None:
    """Observation, reward and termination computed from MuJoCo C's float64 state equal the env's."""
    task = get_task(task_id)
    env = gym.make(task_id).unwrapped
    obs, _ = env.reset(seed=3)
    sim = Sim.from_mujoco(env.model, env.data)
    t = torch.zeros(1, dtype=torch.int64)
    np.testing.assert_array_equal(task.observation(sim, {}, t)[0].numpy(), obs)
    rng = np.random.default_rng(0)
    terminations = 0
    for _ in range(60):  # keeps stepping past termination: the formulas must hold everywhere
        action = rng.uniform(-1.0, 1.0, task.act_dim).astype(np.float32)
        before = task.before_step(sim, {})
        obs, reward, terminated, _, _ = env.step(action)
        t = t + 1
        tr = task.transition(sim, torch.from_numpy(action)[None], before, {}, t)
        np.testing.assert_array_equal(task.observation(sim, tr.state, t)[0].numpy(), obs)
        assert float(tr.reward[0]) == reward
        assert bool(tr.terminated[0]) == terminated
        terminations += terminated
    if task_id != "HalfCheetah-v5":
        assert terminations > 0  # the healthy test was exercised on both sides


@pytest.mark.parametrize("task_id", LOCOMOTION)
def test_constants_are_the_envs(task_id: str) -> None:
    task = get_task(task_id)
    env = gym.make(task_id)
    assert task.max_episode_steps == env.spec.max_episode_steps
    raw = env.unwrapped
    for name in ("forward_reward_weight", "ctrl_cost_weight", "reset_noise_scale", "healthy_reward",
                 "healthy_state_range", "healthy_z_range", "healthy_angle_range"):  # fmt: skip
        if hasattr(raw, f"_{name}"):
            assert getattr(task, name) == getattr(raw, f"_{name}"), name
    assert task.dt == raw.dt and task.frame_skip == raw.frame_skip


def test_registry_and_reference_table() -> None:
    assert set(TASKS) == set(D4RL_REFERENCES)
    assert resolve_task_id("hopper") == "Hopper-v5"
    assert resolve_task_id("walker2d-V5") == "Walker2d-v5"
    assert D4RL_REFERENCES["AdroitHandPen-v1"].episode_steps == 100
    with pytest.raises(UnknownTaskError) as excinfo:
        get_task("Hoper-v5")
    message = str(excinfo.value)
    assert "Hoper-v5" in message
    for task_id in TASKS:
        assert task_id in message


def test_task_copies_leave_the_reference_env_behind() -> None:
    """The gymnasium backend's worker processes get the task without its (unpicklable) env."""
    import copy

    task = get_task("hopper")
    assert task.obs_dim == 11  # builds the reference env
    clone = copy.deepcopy(task)
    assert "reference_env" not in clone.__dict__ and clone.env_id == "Hopper-v5"
    assert clone.obs_dim == 11
