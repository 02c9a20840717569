"""FrankaKitchen-v1 task formulas vs. the gymnasium-robotics env, float64 on MuJoCo C data (no Warp)."""

from __future__ import annotations

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch

from evaluation.tasks.base import Sim
from evaluation.tasks.kitchen import D4RL_KITCHEN_TASKS, KITCHEN_TASKS, FrankaKitchen

gym.register_envs(gymnasium_robotics)


def _initial_state(task: FrankaKitchen, sim: Sim, sample):
    extras = {k: torch.from_numpy(np.asarray(v)[None]) for k, v in sample.extras.items()}
    return task.initial_state(sim, extras)


def test_noise_stream_equals_sequential_draws() -> None:
    a = np.random.default_rng(5).uniform(low=-1.0, high=1.0, size=(3, 59))
    rng = np.random.default_rng(5)
    b = [np.concatenate([rng.uniform(-1.0, 1.0, size=n) for n in (9, 9, 21, 20)]) for _ in range(3)]
    np.testing.assert_array_equal(a, np.stack(b))


def _assert_dict_obs_equal(ours: dict, theirs: dict) -> None:
    """Same nested keys in the same order, and the same float64 values (world 0 of ours)."""
    assert list(ours) == list(theirs)
    for key, value in theirs.items():
        if isinstance(value, dict):
            _assert_dict_obs_equal(ours[key], value)
        else:
            np.testing.assert_array_equal(ours[key][0].numpy(), value)


def test_default_is_the_d4rl_four_task_env() -> None:
    task = FrankaKitchen()
    assert task.make_kwargs == {"tasks_to_complete": ["microwave", "kettle", "light switch", "slide cabinet"]}
    assert list(D4RL_KITCHEN_TASKS) == task.make_kwargs["tasks_to_complete"]
    from yoeo_policies.compat import patch_gymnasium_robotics_kitchen

    patch_gymnasium_robotics_kitchen()
    reference = gym.make("FrankaKitchen-v1", tasks_to_complete=list(D4RL_KITCHEN_TASKS))
    assert task.env_observation_space == reference.observation_space
    assert sorted(task.env_observation_space["achieved_goal"].spaces) == sorted(D4RL_KITCHEN_TASKS)
    assert gym.spaces.flatdim(task.env_observation_space) == 81
    assert task.d4rl_inapplicable_reason() is None
    assert FrankaKitchen(list(reversed(D4RL_KITCHEN_TASKS))).d4rl_inapplicable_reason() is None
    assert "D4RL" in FrankaKitchen(KITCHEN_TASKS).d4rl_inapplicable_reason()
    assert "D4RL" in FrankaKitchen(["microwave", "kettle"]).d4rl_inapplicable_reason()
    for bad in (["dishwasher"], [], "microwave"):
        with pytest.raises(ValueError):
            FrankaKitchen(tasks_to_complete=bad)


@pytest.mark.parametrize("tasks", [None, KITCHEN_TASKS, ("kettle", "microwave")], ids=["d4rl4", "all7", "two"])
@pytest.mark.parametrize("seed", [0, 7])
def test_kitchen_formulas_match_gym(seed: int, tasks) -> None:
    task = FrankaKitchen(tasks)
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
    flat = task.observation(sim, state, t)
    np.testing.assert_array_equal(flat[0].numpy(), obs["observation"])
    _assert_dict_obs_equal(task.observation_dict(sim, state, t, flat), obs)
    np.testing.assert_array_equal(task.flat_env_observation(obs), obs["observation"])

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
        flat = task.observation(sim, state, t)
        np.testing.assert_array_equal(flat[0].numpy(), obs["observation"])
        _assert_dict_obs_equal(task.observation_dict(sim, state, t, flat), obs)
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


def test_default_env_rewards_only_the_four_d4rl_tasks() -> None:
    """With every one of the seven tasks at its goal, the default env pays 4 (D4RL's four) and terminates, as
    gym.make(..., tasks_to_complete=[those four]) does; the other three tasks alone pay nothing."""
    for forced, expected in ((KITCHEN_TASKS, 4.0), (("bottom burner", "top burner", "hinge cabinet"), 0.0)):
        task = FrankaKitchen()
        env = task.make_env()
        unwrapped = env.unwrapped
        sim = Sim.from_mujoco(unwrapped.model, unwrapped.data)
        env.reset(seed=2)
        state = _initial_state(task, sim, task.reset_model(np.random.default_rng(2)))
        t = torch.zeros(1, dtype=torch.int64)
        for name in forced:
            _forced_task_state(env, name)
        zero = np.zeros(9)
        task.action_to_ctrl(torch.from_numpy(zero)[None], sim, state, t)
        _, reward, terminated, _, info = env.step(zero)
        tr = task.transition(sim, torch.from_numpy(zero)[None], {}, state, t + 1)
        assert reward == expected == tr.reward[0].item()
        assert terminated == bool(tr.terminated[0]) == (expected == 4.0) == bool(tr.success[0])
        assert set(info["step_task_completions"]) <= set(D4RL_KITCHEN_TASKS)
        completed = {n for n, c in zip(KITCHEN_TASKS, tr.state["completed"][0].tolist()) if c}
        assert completed == (set(D4RL_KITCHEN_TASKS) if expected else set())
