"""MuJoCo Warp (CPU device) against Gymnasium on MuJoCo C for the same seeds and actions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from evaluation.tasks import get_task
from evaluation.warp_env import WarpBatchEnv

LOCOMOTION = ["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"]
SEEDS = [0, 1]
STEPS = 120


def _actions(act_dim: int, steps: int) -> np.ndarray:
    """Moderate random actions (the reference study's stream, scaled by 0.3): full-scale random
    actions make the fallen walker and the cheetah chaotic, where a 1e-7 change of the float64
    state alone grows to 1e-1 within 50 steps, so no float32 simulator could be compared there."""
    rng = np.random.default_rng(12345)
    return (0.3 * rng.uniform(-1.0, 1.0, (steps, len(SEEDS), act_dim))).astype(np.float32)


@pytest.mark.parametrize("task_id", LOCOMOTION)
def test_rollout_parity_with_gymnasium(task_id: str) -> None:
    """Observations, rewards and dones agree to float32 accuracy over 120 steps (past termination)."""
    task = get_task(task_id)
    env = WarpBatchEnv(task, len(SEEDS), device="cpu")
    obs = env.reset(seeds=SEEDS).numpy()
    refs = [gym.make(task_id) for _ in SEEDS]
    ref_obs = np.stack([ref.reset(seed=s)[0] for ref, s in zip(refs, SEEDS)])
    np.testing.assert_allclose(obs, ref_obs, rtol=0, atol=1e-6)

    obs_err, reward_err, terminations = [], [], 0
    for step, action in enumerate(_actions(task.act_dim, STEPS)):
        out = env.step(torch.from_numpy(action))
        for i, ref in enumerate(refs):
            # unwrapped: keep comparing after termination and beyond any time limit
            ref_o, ref_r, ref_term, _, _ = ref.unwrapped.step(action[i])
            obs_err.append(np.abs(out.obs[i].numpy() - ref_o).max())
            reward_err.append(abs(float(out.reward[i]) - ref_r))
            assert bool(out.terminated[i]) == ref_term, f"termination differs at step {step}, world {i}"
            terminations += ref_term
    # measured (mujoco 4.0.1 / mujoco-warp 4.0.0): obs <= 2.1e-4 (walker), 3e-5 (hopper), 1.5e-5 (cheetah)
    assert max(obs_err) < 1e-3, max(obs_err)
    assert np.median(obs_err) < 1e-4
    assert max(reward_err) < 1e-3, max(reward_err)
    if task_id != "HalfCheetah-v5":
        assert terminations > 0


@pytest.mark.parametrize("task_id", LOCOMOTION)
def test_one_step_parity_with_gymnasium(task_id: str) -> None:
    """Re-synced to MuJoCo C's state before every step, one Warp step is float32-close to C's."""
    task = get_task(task_id)
    env = WarpBatchEnv(task, 1, device="cpu")
    env.reset(seeds=[5])
    ref = gym.make(task_id).unwrapped
    ref.reset(seed=5)
    errors = []
    for action in _actions(task.act_dim, 100)[:, 0]:
        for name in ("qpos", "qvel", "qacc_warmstart"):
            env.sim.data(name)[0] = torch.from_numpy(getattr(ref.data, name))
        out = env.step(torch.from_numpy(action)[None])
        ref_o, _, _, _, _ = ref.step(action)
        errors.append(np.abs(out.obs[0].numpy() - ref_o).max())
    assert np.median(errors) < 1e-5, np.median(errors)
    assert max(errors) < 2e-4, max(errors)


def test_graph_replay_equals_eager_launches() -> None:
    task = get_task("Hopper-v5")
    graph, eager = (WarpBatchEnv(task, 3, device="cpu", graph=g) for g in (True, False))
    assert graph.uses_graph and not eager.uses_graph
    for env in (graph, eager):
        env.reset(seeds=11)
    for action in _actions(task.act_dim, 30).reshape(-1, task.act_dim)[:30]:
        a = torch.from_numpy(np.tile(action, (3, 1)))
        out_g, out_e = graph.step(a), eager.step(a)
        assert torch.equal(out_g.obs, out_e.obs) and torch.equal(out_g.reward, out_e.reward)


def test_frozen_worlds_stay_put_and_others_are_unaffected() -> None:
    task = get_task("Hopper-v5")
    env = WarpBatchEnv(task, 3, device="cpu")
    solo = WarpBatchEnv(task, 1, device="cpu")
    env.reset(seeds=[4, 5, 6])
    solo.reset(seeds=[5])
    active = torch.tensor([True, True, False])
    frozen_qpos = env.sim.qpos[2].clone()
    frozen_obs = env.obs[2].clone()
    for action in _actions(task.act_dim, 40)[:, 0]:
        out = env.step(torch.from_numpy(np.tile(action, (3, 1))), active=active)
        ref = solo.step(torch.from_numpy(action)[None])
        assert torch.equal(out.obs[1], ref.obs[0])  # batch neighbours do not change a world's result
        assert out.reward[2] == 0 and not out.terminated[2] and not out.truncated[2]
    assert torch.equal(env.sim.qpos[2], frozen_qpos) and torch.equal(env.obs[2], frozen_obs)
    assert int(env.t[2]) == 0 and int(env.t[1]) == 40


def test_step_outputs_are_not_changed_by_later_steps_and_resets_keep_the_state_tensors() -> None:
    """The env updates its state in place (what a captured step needs), yet hands out observations that later
    steps and resets leave alone; the task state's tensors survive resets (a captured step reads them)."""
    task = get_task("Hopper-v5")
    env = WarpBatchEnv(task, 3, device="cpu")
    first = env.reset(seeds=0)
    kept = first.clone()
    out = env.step(torch.full((3, task.act_dim), 0.5))
    kept_step = out.obs.clone()
    tensors = {key: value for key, value in env.state.items()}
    env.step(torch.full((3, task.act_dim), -0.5))
    env.reset(seeds=7, mask=np.array([True, False, True]))
    assert torch.equal(first, kept) and torch.equal(out.obs, kept_step)
    assert not torch.equal(env.obs, kept_step)
    assert all(env.state[key] is value for key, value in tensors.items())
    assert not env.uses_step_graph and env.step_graph_error is None


def test_step_graph_needs_cuda() -> None:
    with pytest.raises(ValueError, match="step_graph=True needs a CUDA device"):
        WarpBatchEnv(get_task("HalfCheetah-v5"), 2, device="cpu", step_graph=True)


@pytest.mark.parametrize("task_id", ["HalfCheetah-v5", "Hopper-v5"])
def test_fused_step_agrees_with_the_unfused_one(task_id: str) -> None:
    """``fuse_ops`` compiles the torch work around the physics: same observations, rewards and flags (to float
    rounding), frozen worlds frozen, resets between steps honoured."""
    task = get_task(task_id)
    plain, fused = (WarpBatchEnv(task, 4, device="cpu", fuse_ops=f) for f in (False, True))
    assert fused.fuses_ops and not plain.fuses_ops
    for env in (plain, fused):
        env.reset(seeds=0)
    gen = torch.Generator().manual_seed(0)
    active = torch.ones(4, dtype=torch.bool)
    for step in range(16):
        if step == 5:
            active[::3] = False
        if step == 10:
            for env in (plain, fused):
                env.reset(seeds=40, mask=np.array([False, True, False, True]))
        action = torch.rand(4, task.act_dim, generator=gen) * 2 - 1
        a, b = plain.step(action, active), fused.step(action, active)
        for name in ("obs", "reward", "terminated", "truncated", "nonfinite", "overflow"):
            torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(fused.sim.qpos, plain.sim.qpos, rtol=1e-6, atol=1e-6)
