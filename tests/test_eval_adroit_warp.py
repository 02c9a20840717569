"""Adroit tasks on MuJoCo Warp (Warp's CPU device, a few worlds) vs. the gymnasium-robotics envs.

Actions are a fixed smooth open-loop policy (per-world sinusoids): per-step uniform noise slams the
fingers into the objects and makes the float64 reference itself chaotic (a 1e-7 qpos perturbation of
MuJoCo C grows to ~1e-4 in 100 Door steps), which would test the chaos, not the port.
"""

from __future__ import annotations

from functools import cache

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch

from evaluation.tasks import get_task

gym.register_envs(gymnasium_robotics)
pytestmark = pytest.mark.slow

SEEDS = [10, 11, 12]


def smooth_actions(nworld: int, act_dim: int, nsteps: int, amplitude: float, seed: int = 0) -> np.ndarray:
    """``(nsteps, nworld, act_dim)`` float32 sinusoids with periods of 20-60 steps."""
    rng = np.random.default_rng(seed)
    period = rng.uniform(20, 60, size=(nworld, act_dim))
    phase = rng.uniform(0, 2 * np.pi, size=(nworld, act_dim))
    t = np.arange(nsteps)[:, None, None]
    return (amplitude * np.sin(2 * np.pi * t / period + phase)).astype(np.float32)


@cache
def warp_env(name: str, nworld: int = len(SEEDS)):
    from evaluation.warp_env import WarpBatchEnv

    return WarpBatchEnv(get_task(name), nworld=nworld, device="cpu")


def rollout(name: str, actions: np.ndarray, seeds: list[int]) -> dict[str, np.ndarray]:
    """Run gym and Warp side by side; per-step max |obs|/|reward| errors and both returns."""
    wenv = warp_env(name, len(seeds))
    task = wenv.task
    envs = [task.make_env() for _ in seeds]
    gym_obs = np.stack([e.reset(seed=s)[0] for e, s in zip(envs, seeds)])
    warp_obs = wenv.reset(seeds=seeds).numpy()
    out = {"reset_obs": np.abs(gym_obs - warp_obs).max(), "obs": [], "reward": [], "flags": 0}
    returns = np.zeros((2, len(seeds)))
    for a in actions:
        step = wenv.step(torch.from_numpy(a))
        results = [e.step(a[i]) for i, e in enumerate(envs)]
        obs = np.stack([r[0] for r in results])
        reward = np.array([r[1] for r in results])
        success = np.array([r[4]["success"] for r in results])
        truncated = np.array([r[3] for r in results])
        terminated = np.array([r[2] for r in results])
        out["obs"].append(np.abs(obs - step.obs.numpy()).max())
        out["reward"].append(np.abs(reward - step.reward.numpy()).max())
        out["flags"] += int((success != step.success.numpy()).sum() + (truncated != step.truncated.numpy()).sum()
                            + (terminated != step.terminated.numpy()).sum())
        assert not step.overflow.any() and not step.nonfinite.any()
        returns += np.stack([reward, step.reward.numpy()])
    out["obs"], out["reward"] = np.array(out["obs"]), np.array(out["reward"])
    out["returns"] = returns
    return out


@pytest.mark.parametrize("name", ["door", "hammer", "pen", "relocate"])
def test_warp_reset_matches_gym(name: str) -> None:
    wenv = warp_env(name)
    task = wenv.task
    envs = [task.make_env() for _ in SEEDS]
    gym_obs = np.stack([e.reset(seed=s)[0] for e, s in zip(envs, SEEDS)])
    warp_obs = wenv.reset(seeds=SEEDS).numpy()
    np.testing.assert_allclose(warp_obs, gym_obs, rtol=0, atol=2e-6)
    for i, env in enumerate(envs):
        for field in task.batched_model_fields:
            expected = getattr(env.unwrapped.model, field).astype(np.float32)
            np.testing.assert_array_equal(wenv.sim.model(field)[i].numpy(), expected)
        np.testing.assert_array_equal(wenv.sim.qpos[i].numpy(), env.unwrapped.data.qpos.astype(np.float32))
        assert not wenv.sim.qvel[i].any()


# Steps over which trajectories must agree to float32-level drift, and the bound. Beyond them, MuJoCo
# Warp's cylinder multi-contact (cylinder-box / cylinder-capsule pairs: Door's handle and frame posts,
# the pen, the hammer head) differs from MuJoCo C at contact onset, e.g. Door seed 10 step 46-47:
# C 2 then 1 palm/handle contacts (dist -7.2e-3, -1.33e-2), Warp 2 and 2 (-1.21e-2, -1.02e-2),
# one-step qvel error 5.5. Relocate's ball (sphere) and table (box) have no such pairs.
# Pen and Hammer make that first contact when the object lands (step 4-6), hence their short horizon;
# measured over 20 steps (seeds 10-12): obs error 0.16 (Hammer, its clipped qvel at the impact of the
# head on the table) / 2.4e-3 (Pen); reward error < 4e-5 for both.
STRICT = {"relocate": (200, 1e-3), "door": (30, 2e-4), "hammer": (4, 1e-5), "pen": (3, 1e-5)}
SHORT = {"hammer": (20, 0.5, 1e-3), "pen": (20, 1e-2, 1e-3)}


@pytest.mark.parametrize("name", ["door", "hammer", "pen", "relocate"])
def test_warp_parity(name: str) -> None:
    """Per-step agreement over the strict horizon, flags every step, returns over the 200-step episode."""
    task = warp_env(name).task
    out = rollout(name, smooth_actions(len(SEEDS), task.act_dim, 200, 0.7), SEEDS)
    steps, bound = STRICT[name]
    assert out["reset_obs"] < 2e-6
    assert out["obs"][:steps].max() < bound, out["obs"][:steps].max()
    assert out["reward"][:steps].max() < 10 * bound, out["reward"][:steps].max()
    if name in SHORT:
        short, obs_bound, reward_bound = SHORT[name]
        assert out["obs"][:short].max() < obs_bound and out["reward"][:short].max() < reward_bound
    # success/terminated/truncated: exact on the strict horizon (truncation at 200 always)
    assert out["flags"] <= (0 if steps == 200 else 2 * len(SEEDS)), out["flags"]
    if name not in SHORT:  # pen and hammer diverge after contact onset: their returns are compared below
        gym_returns, warp_returns = out["returns"]
        scale = np.abs(gym_returns).mean() + 1.0
        assert abs(gym_returns.mean() - warp_returns.mean()) < 0.05 * scale, out["returns"]


DISTRIBUTION_SEEDS = list(range(10, 34))


@pytest.mark.parametrize("name", sorted(SHORT))
def test_warp_return_distribution_matches_gym(name: str) -> None:
    """Pen and hammer: 24 episodes of the fixed smooth policy have the same mean return on both simulators (within
    3 standard errors) and a similar spread. Measured with MuJoCo Warp 4.2.0: pen -489 (sd 331) vs -499 (320),
    hammer -307.0 (94) vs -307.9 (91); three episodes alone differed by 26% of the mean for pen (-328 vs -454)."""
    task = warp_env(name, len(DISTRIBUTION_SEEDS)).task
    out = rollout(name, smooth_actions(len(DISTRIBUTION_SEEDS), task.act_dim, 200, 0.7), DISTRIBUTION_SEEDS)
    gym_returns, warp_returns = out["returns"]
    n = len(DISTRIBUTION_SEEDS)
    standard_error = np.sqrt(gym_returns.var(ddof=1) / n + warp_returns.var(ddof=1) / n)
    assert abs(gym_returns.mean() - warp_returns.mean()) < 3 * standard_error, out["returns"]
    assert 0.67 < warp_returns.std(ddof=1) / gym_returns.std(ddof=1) < 1.5, out["returns"]
