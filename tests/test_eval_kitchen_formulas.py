"""FrankaKitchen-v1 task formulas vs. the gymnasium-robotics env, float64 on MuJoCo C data (no Warp)."""

from __future__ import annotations

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch

from evaluation.tasks.base import Sim
from evaluation.tasks.kitchen import KITCHEN_TASKS, FrankaKitchen

gym.register_envs(gymnasium_robotics)


def _initial_state(task: FrankaKitchen, sim: Sim, sample):
    extras = {k: torch.from_numpy(np.asarray(v)[None]) for k, v in sample.extras.items()}
    return task.initial_state(sim, extras)


def test_noise_stream_equals_sequential_draws() -> None:
    a = np.random.default_rng(5).uniform(low=-1.0, high=1.0, size=(3, 59))
    rng = np.random.default_rng(5)
    b = [np.concatenate([rng.uniform(-1.0, 1.0, size=n) for n in (9, 9, 21, 20)]) for _ in range(3)]
    np.testing.assert_array_equal(a, np.stack(b))


@pytest.mark.parametrize("seed", [0, 7])
def test_kitchen_formulas_match_gym(seed: int) -> None:
    task = FrankaKitchen()
    env = task.make_env()
    unwrapped = env.unwrapped
    sim = Sim.from_mujoco(unwrapped.model, unwrapped.data)
    assert task.frame_skip == 40 and task.max_episode_steps == env.spec.max_episode_steps == 280
    assert task.obs_dim == 59 and task.act_dim == 9

    obs, _ = env.reset(seed=seed)
    sample = task.reset_model(np.random.default_rng(seed))
    np.testing.assert_array_equal(sample.qpos, unwrapped.data.qpos)
    np.testing.assert_array_equal(sample.qvel, unwrapped.data.qvel)
    state = _initial_state(task, sim, sample)
    t = torch.zeros(1, dtype=torch.int64)
    np.testing.assert_array_equal(task.observation(sim, state, t)[0].numpy(), obs["observation"])

    rng = np.random.default_rng(seed + 100)
    for _ in range(30):
        action = rng.uniform(-1.2, 1.2, size=9)
        act = torch.from_numpy(action)[None]
        ctrl = task.action_to_ctrl(act, sim, state, t)[0].numpy()
        obs, reward, terminated, truncated, info = env.step(action)
        np.testing.assert_array_equal(ctrl, unwrapped.data.ctrl)
        t = t + 1
        tr = task.transition(sim, act, {}, state, t)
        state = tr.state
        np.testing.assert_array_equal(task.observation(sim, state, t)[0].numpy(), obs["observation"])
        assert tr.reward[0].item() == reward
        assert bool(tr.terminated[0]) == terminated
        remaining = {name for name, r in zip(KITCHEN_TASKS, state["remaining"][0].tolist()) if r}
        assert remaining == set(info["tasks_to_complete"])
        assert bool(tr.success[0]) == task.info_success(info)


def _forced_task_state(env, task_name: str) -> None:
    """Put one task's joints at its goal so that the next step completes it."""
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    data = env.unwrapped.data
    data.qpos[OBS_ELEMENT_INDICES[task_name]] = OBS_ELEMENT_GOALS[task_name]


def test_kitchen_reward_masks_and_termination() -> None:
    """Completions pay once, are removed, and completing every task terminates (subset of tasks)."""
    task = FrankaKitchen(tasks_to_complete=["microwave", "slide cabinet"])
    env = task.make_env()
    unwrapped = env.unwrapped
    sim = Sim.from_mujoco(unwrapped.model, unwrapped.data)
    env.reset(seed=1)
    state = _initial_state(task, sim, task.reset_model(np.random.default_rng(1)))
    t = torch.zeros(1, dtype=torch.int64)
    zero = np.zeros(9)
    for step, forced in enumerate(["microwave", None, "slide cabinet", None]):
        if forced:
            _forced_task_state(env, forced)
        ctrl = task.action_to_ctrl(torch.from_numpy(zero)[None], sim, state, t)[0].numpy()
        _, reward, terminated, _, info = env.step(zero)
        np.testing.assert_array_equal(ctrl, unwrapped.data.ctrl)
        t = t + 1
        tr = task.transition(sim, torch.from_numpy(zero)[None], {}, state, t)
        state = tr.state
        assert tr.reward[0].item() == reward, step
        assert bool(tr.terminated[0]) == terminated
    assert terminated and bool(tr.success[0])
    completed = {n for n, c in zip(KITCHEN_TASKS, state["completed"][0].tolist()) if c}
    assert completed == {"microwave", "slide cabinet"}
    with pytest.raises(ValueError):
        FrankaKitchen(tasks_to_complete=["dishwasher"])
