"""FrankaKitchen-v1 on MuJoCo Warp (Warp's CPU device, a few worlds) vs. the gymnasium-robotics env.

Near-zero actions: the arm is then driven by the env's own noisy-observation feedback (ctrl = noisy last
qpos + vel*dt), which exercises the pre-drawn noise stream and the stateful controller. Even so the arm
sags onto its pedestal around step 70-80 in every world: the world cylinder (geom 1, r 0.12) against
panda link5's mesh, a cylinder-mesh multi-contact that MuJoCo Warp resolves slightly differently
(contact depths differ by ~3e-5, one-step qvel error up to 4e-2), after which trajectories drift
(obs error 2.5e-2 at step 100). The strict check therefore stops at step 60.

The env is the default, D4RL's four-task one (``tasks_to_complete`` = microwave, kettle, light switch, slide
cabinet); its Dict observation (``obs_dict``) is checked against Gymnasium's at every step, and a tiny policy
with a dict_flatten adapter (81 numbers) is evaluated end to end on both backends.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import torch

import evaluation
from evaluation.tasks import get_task
from kitchen_support import Recording, tiny_policy
from evaluation.tasks.kitchen import D4RL_KITCHEN_TASKS

pytestmark = pytest.mark.slow

SEEDS = [0, 1, 2]


@cache
def warp_env():
    from evaluation.warp_env import WarpBatchEnv

    return WarpBatchEnv(get_task("kitchen"), nworld=len(SEEDS), device="cpu", dict_observations=True)


def _dict_obs_error(warp: dict, gym_obs: list[dict]) -> float:
    """Max |warp - gym| over every leaf and world; the nested keys must be the env's, in its order."""
    worst = 0.0
    for i, theirs in enumerate(gym_obs):
        assert list(warp) == list(theirs)
        for key, value in theirs.items():
            if isinstance(value, dict):
                assert list(warp[key]) == list(value), key
                for name, leaf in value.items():
                    ours = warp[key][name]
                    assert isinstance(ours, torch.Tensor) and ours.shape == (len(gym_obs), *leaf.shape)
                    worst = max(worst, float(np.abs(ours[i].numpy() - leaf).max()))
            else:
                worst = max(worst, float(np.abs(warp[key][i].numpy() - value).max()))
    return worst


def test_kitchen_warp_parity() -> None:
    wenv = warp_env()
    task = wenv.task
    assert task.make_kwargs == {"tasks_to_complete": list(D4RL_KITCHEN_TASKS)}
    envs = [task.make_env() for _ in SEEDS]
    resets = [e.reset(seed=s)[0] for e, s in zip(envs, SEEDS)]
    gym_obs = np.stack([r["observation"] for r in resets])
    warp_obs = wenv.reset(seeds=SEEDS).numpy()
    np.testing.assert_allclose(warp_obs, gym_obs, rtol=0, atol=2e-6)
    assert _dict_obs_error(wenv.obs_dict, resets) < 2e-6
    for i, env in enumerate(envs):
        np.testing.assert_array_equal(wenv.sim.qpos[i].numpy(), env.unwrapped.data.qpos.astype(np.float32))
    rng = np.random.default_rng(3)
    obs_err, dict_err, reward_err, flags = [], [], [], 0
    for _ in range(60):
        action = 1e-3 * rng.uniform(-1, 1, size=(len(SEEDS), 9))
        step = wenv.step(torch.from_numpy(action))
        results = [e.step(action[i]) for i, e in enumerate(envs)]
        obs = np.stack([r[0]["observation"] for r in results])
        obs_err.append(np.abs(obs - step.obs.numpy()).max())
        dict_err.append(_dict_obs_error(step.obs_dict, [r[0] for r in results]))
        reward_err.append(np.abs(np.array([r[1] for r in results]) - step.reward.numpy()).max())
        flags += int((np.array([r[2] for r in results]) != step.terminated.numpy()).sum())
        flags += int((np.array([r[3] for r in results]) != step.truncated.numpy()).sum())
        assert not step.overflow.any() and not step.nonfinite.any()
    assert max(obs_err) < 1e-4, obs_err
    assert max(dict_err) < 1e-4, dict_err
    assert max(reward_err) == 0.0 and flags == 0


def test_kitchen_dict_policy_end_to_end_on_warp_and_gymnasium() -> None:
    """A dict_flatten (81) policy packed with a flat one on one Warp batch: the dict policy's inputs match
    the gymnasium backend's for the same seeds, the flat one gets (B, 59) tensors; same episode outcomes."""
    flat_seen: list[torch.Tensor] = []

    def flat_policy(obs):
        flat_seen.append(obs)
        return torch.zeros(obs.shape[0], 9, device=obs.device)

    on_warp, on_gym = Recording(tiny_policy()), Recording(tiny_policy())
    kwargs = dict(episodes=2, seed=3, max_episode_steps=4, progress=False)
    warp_results = evaluation.evaluate_many({"bc": on_warp, "flat": flat_policy}, "FrankaKitchen-v1",
                                            backend="warp", device="cpu", **kwargs)
    gym_result = evaluation.evaluate(on_gym, "FrankaKitchen-v1", backend="gymnasium", vectorization="sync",
                                     num_envs=2, **kwargs)
    assert isinstance(on_warp.inputs[1]["achieved_goal"]["kettle"], torch.Tensor)
    assert all(obs.shape == (2, 59) for obs in flat_seen)
    warp_in, gym_in = on_warp.flat_inputs(), on_gym.flat_inputs()
    assert len(gym_in) == 4 and len(warp_in) >= 4 and all(x.shape == (2, 81) for x in warp_in)
    for step in range(4):
        np.testing.assert_allclose(warp_in[step], gym_in[step], rtol=0, atol=1e-4)
    for result in (*warp_results, gym_result):
        assert result.env_kwargs == {"tasks_to_complete": list(D4RL_KITCHEN_TASKS)}
        assert [r.length for r in result.records] == [4, 4] and result.score() == 0.0
    assert [r.episode_return for r in warp_results[0].records] == [r.episode_return for r in gym_result.records]


def test_kitchen_task_state_is_updated_in_place_across_steps_and_resets() -> None:
    """The task state (observation noise, remaining and completed tasks) keeps its tensors through steps and
    partial resets, which a captured env step relies on; a reset world gets its fresh episode state."""
    from evaluation.warp_env import WarpBatchEnv

    env = WarpBatchEnv(get_task("kitchen"), nworld=2, device="cpu", dict_observations=True)
    env.reset(seeds=[5, 6])
    tensors = dict(env.state)
    noise0 = env.state["obs_noise"].clone()
    env.step(torch.zeros(2, 9))
    env.state["remaining"][1] = False  # as if world 1 had completed its tasks
    env.reset(seeds=[None, 9], mask=np.array([False, True]))
    assert set(env.state) == set(tensors) and all(env.state[k] is v for k, v in tensors.items())
    assert env.state["remaining"][1].sum() == len(D4RL_KITCHEN_TASKS)
    torch.testing.assert_close(env.state["obs_noise"][0], noise0[0])
    assert not torch.equal(env.state["obs_noise"][1], noise0[1])
