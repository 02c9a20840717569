"""FrankaKitchen-v1 on MuJoCo Warp (Warp's CPU device, a few worlds) vs. the gymnasium-robotics env.

Near-zero actions: the arm is then driven by the env's own noisy-observation feedback (ctrl = noisy last
qpos + vel*dt), which exercises the pre-drawn noise stream and the stateful controller. Even so the arm
sags onto its pedestal around step 70-80 in every world: the world cylinder (geom 1, r 0.12) against
panda link5's mesh, a cylinder-mesh multi-contact that MuJoCo Warp resolves slightly differently
(contact depths differ by ~3e-5, one-step qvel error up to 4e-2), after which trajectories drift
(obs error 2.5e-2 at step 100). The strict check therefore stops at step 60.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import torch

from evaluation.tasks import get_task

pytestmark = pytest.mark.slow

SEEDS = [0, 1, 2]


@cache
def warp_env():
    from evaluation.warp_env import WarpBatchEnv

    return WarpBatchEnv(get_task("kitchen"), nworld=len(SEEDS), device="cpu")


def test_kitchen_warp_parity() -> None:
    wenv = warp_env()
    task = wenv.task
    envs = [task.make_env() for _ in SEEDS]
    gym_obs = np.stack([e.reset(seed=s)[0]["observation"] for e, s in zip(envs, SEEDS)])
    warp_obs = wenv.reset(seeds=SEEDS).numpy()
    np.testing.assert_allclose(warp_obs, gym_obs, rtol=0, atol=2e-6)
    for i, env in enumerate(envs):
        np.testing.assert_array_equal(wenv.sim.qpos[i].numpy(), env.unwrapped.data.qpos.astype(np.float32))
    rng = np.random.default_rng(3)
    obs_err, reward_err, flags = [], [], 0
    for _ in range(60):
        action = 1e-3 * rng.uniform(-1, 1, size=(len(SEEDS), 9))
        step = wenv.step(torch.from_numpy(action))
        results = [e.step(action[i]) for i, e in enumerate(envs)]
        obs = np.stack([r[0]["observation"] for r in results])
        obs_err.append(np.abs(obs - step.obs.numpy()).max())
        reward_err.append(np.abs(np.array([r[1] for r in results]) - step.reward.numpy()).max())
        flags += int((np.array([r[2] for r in results]) != step.terminated.numpy()).sum())
        flags += int((np.array([r[3] for r in results]) != step.truncated.numpy()).sum())
        assert not step.overflow.any() and not step.nonfinite.any()
    assert max(obs_err) < 1e-4, obs_err
    assert max(reward_err) == 0.0 and flags == 0
