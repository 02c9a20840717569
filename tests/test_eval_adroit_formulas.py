"""Adroit task formulas vs. the gymnasium-robotics envs, in float64 on MuJoCo C data (no Warp)."""

from __future__ import annotations

import gymnasium as gym
import gymnasium_robotics
import mujoco
import numpy as np
import pytest
import torch

from evaluation.tasks.adroit_common import build_warp_model, np_dot3, np_norm3
from evaluation.tasks.base import numpy_sum
from evaluation.tasks.adroit_door import AdroitHandDoor
from evaluation.tasks.adroit_hammer import AdroitHandHammer
from evaluation.tasks.adroit_pen import D4RL_PEN_EPISODE_STEPS, AdroitHandPen
from evaluation.tasks.adroit_relocate import AdroitHandRelocate
from evaluation.tasks.base import ResetSample, Sim

gym.register_envs(gymnasium_robotics)

TASKS = [AdroitHandDoor, AdroitHandHammer, AdroitHandPen, AdroitHandRelocate]
# Hammer: quat2euler's atan2 (libm vs torch) and the BLAS-ordered ||qvel|| may differ by an ulp. Rewards: NumPy's
# norms and dots of 3-vectors go through OpenBLAS's ddot, whose summation order depends on the CPU's kernel.
OBS_ATOL = {AdroitHandHammer: 1e-15}
REWARD_ATOL = 1e-14


def _state(task, sample: ResetSample, sim: Sim):
    extras = {k: torch.from_numpy(np.asarray(v, dtype=np.float64)[None]) for k, v in sample.extras.items()}
    return task.initial_state(sim, extras)


def _check_reset(task, env, sample: ResetSample) -> None:
    model, data = env.unwrapped.model, env.unwrapped.data
    for name, value in sample.model_fields.items():
        np.testing.assert_array_equal(getattr(model, name), value, err_msg=name)
    np.testing.assert_array_equal(sample.qpos, data.qpos)
    np.testing.assert_array_equal(sample.qvel, data.qvel)
    if isinstance(task, AdroitHandPen):
        assert sample.extras["pen_length"] == env.unwrapped.pen_length
        assert sample.extras["tar_length"] == env.unwrapped.tar_length


@pytest.mark.parametrize("reward_type", ["dense", "sparse"])
@pytest.mark.parametrize("task_cls", TASKS, ids=lambda c: c.__name__)
def test_formulas_match_gym(task_cls, reward_type: str) -> None:
    task = task_cls(reward_type=reward_type)
    env = gym.make(task.env_id)
    unwrapped = env.unwrapped
    sim = Sim.from_mujoco(unwrapped.model, unwrapped.data)
    assert task.obs_dim == env.observation_space.shape[0]
    assert task.max_episode_steps == env.spec.max_episode_steps == 200
    rng = np.random.default_rng(1)
    obs_atol, rew_atol = OBS_ATOL.get(task_cls, 0.0), REWARD_ATOL
    persistent = np.random.default_rng(999)
    for episode, seed in enumerate([3, 4, None]):
        # the last episode resets without a seed: both generators just continue
        generator = persistent if seed is None else np.random.default_rng(seed)
        if seed is None:
            env.reset(seed=999)
            task.reset_model(persistent)
        obs, _ = env.reset(seed=seed)
        sample = task.reset_model(generator)
        _check_reset(task, env, sample)
        state = _state(task, sample, sim)
        t = torch.zeros(1, dtype=torch.int64)
        np.testing.assert_allclose(task.observation(sim, state, t)[0].numpy(), obs, rtol=0, atol=obs_atol)
        for step in range(25):
            action = rng.uniform(-1.3, 1.3, size=task.act_dim).astype(np.float32)
            ctrl = task.action_to_ctrl(torch.from_numpy(action)[None], sim, state, t)[0].numpy()
            obs, reward, terminated, truncated, info = env.step(action)
            np.testing.assert_array_equal(ctrl, unwrapped.data.ctrl)
            t = t + 1
            tr = task.transition(sim, torch.from_numpy(action)[None], {}, state, t)
            np.testing.assert_allclose(task.observation(sim, tr.state, t)[0].numpy(), obs, rtol=0, atol=obs_atol)
            assert abs(tr.reward[0].item() - reward) <= rew_atol, (episode, step)
            assert bool(tr.success[0]) == info["success"] == task.info_success(info)
            assert bool(tr.terminated[0]) == terminated is False


def test_helpers_match_numpy() -> None:
    rng = np.random.default_rng(0)
    for n in (3, 7, 8, 30, 33, 36, 59):
        x = rng.normal(size=(200, n))
        ref = np.array([np.sum(row) for row in x])
        np.testing.assert_array_equal(numpy_sum(torch.from_numpy(x)).numpy(), ref)
    a, b = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    ref = np.array([np.dot(u, v) for u, v in zip(a, b)])
    # any summation order of three products is within 2 eps of their absolute sum (cancellation makes ulps unfair)
    dots = np_dot3(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    assert np.all(np.abs(dots - ref) <= 2 * np.finfo(np.float64).eps * np.abs(a * b).sum(axis=1))
    norms = np.array([np.linalg.norm(u) for u in a])
    np.testing.assert_array_max_ulp(np_norm3(torch.from_numpy(a)).numpy(), norms, maxulp=2)


@pytest.mark.parametrize("task_cls", TASKS, ids=lambda c: c.__name__)
def test_warp_model_duplicates_repeated_pair(task_cls) -> None:
    task = task_cls()
    env_model = task.mj_model
    warp_model = task.warp_mj_model()
    assert warp_model.ngeom == env_model.ngeom + 1
    assert warp_model.npair == env_model.npair
    pairs = {(int(a), int(b)) for a, b in zip(warp_model.pair_geom1, warp_model.pair_geom2)}
    assert len(pairs) == warp_model.npair  # no geom pair repeats any more
    ghost = mujoco.mj_name2id(warp_model, mujoco.mjtObj.mjOBJ_GEOM, "C_rfdistal__pair_copy1")
    assert ghost >= 0 and ghost in warp_model.pair_geom1
    assert warp_model.geom_contype[ghost] == warp_model.geom_conaffinity[ghost] == 0
    for name in ("body_mass", "body_inertia", "actuator_gainprm", "actuator_biasprm"):
        np.testing.assert_array_equal(getattr(warp_model, name), getattr(env_model, name))
    # MuJoCo Warp is told to use the primitive box-box collider (MuJoCo C always does); in MuJoCo C
    # the flag would switch convex pairs to libccd, so clear it for the C-side check below
    nativeccd = int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)
    assert warp_model.opt.disableflags & nativeccd and not env_model.opt.disableflags & nativeccd
    warp_model.opt.disableflags &= ~nativeccd
    # contact behaviour in MuJoCo C is unchanged by the ghost geom
    d_env, d_warp = mujoco.MjData(env_model), mujoco.MjData(warp_model)
    rng = np.random.default_rng(0)
    for _ in range(30):
        ctrl = rng.uniform(*env_model.actuator_ctrlrange.T)
        d_env.ctrl[:] = d_warp.ctrl[:] = ctrl
        mujoco.mj_step(env_model, d_env, nstep=5)
        mujoco.mj_step(warp_model, d_warp, nstep=5)
    np.testing.assert_allclose(d_warp.qpos, d_env.qpos, rtol=0, atol=1e-9)
    assert build_warp_model(task.xml_file, env_model).ngeom == warp_model.ngeom


def test_pen_d4rl_episode_option() -> None:
    assert AdroitHandPen().max_episode_steps == 200
    assert AdroitHandPen(max_episode_steps=D4RL_PEN_EPISODE_STEPS).max_episode_steps == 100
    with pytest.raises(ValueError):
        AdroitHandDoor(reward_type="shaped")
