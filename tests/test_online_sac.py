"""SAC: the update learns a continuous bandit; TD targets bootstrap truncations, not terminations; the trainer stores
the real final observation whatever the vector env's autoreset mode."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

from yoeo_policies.online import OnlineTrainConfig, OnlineTrainer, ReplayBuffer, SACAgent, SACConfig


def test_sac_update_learns_the_rewarding_action_of_a_continuous_bandit():
    torch.manual_seed(0)
    config = SACConfig(hidden=(32, 32), batch_size=128, policy_lr=3e-3, q_lr=3e-3, init_alpha=0.1)
    agent = SACAgent(1, 1, config)
    agent.make_optimizers()
    buffer = ReplayBuffer(2000, 1, 1)
    actions = torch.rand(2000, 1) * 2 - 1
    obs = torch.zeros(2000, 1)
    buffer.add(obs, actions, -4 * (actions[:, 0] - 0.5) ** 2, obs, torch.ones(2000))  # one-step episodes

    def mean_reward() -> float:
        sampled = agent.act(torch.zeros(2000, 1))
        return float((-4 * (sampled - 0.5) ** 2).mean())

    before = mean_reward()
    for _ in range(500):
        metrics = agent.update(buffer.sample(config.batch_size))
    assert abs(float(agent.act(torch.zeros(1, 1), deterministic=True)) - 0.5) < 0.1
    assert before < -0.8 and mean_reward() > -0.1
    assert float(metrics["alpha"]) < 0.1  # entropy tuning lowered the temperature towards the target
    q = agent.critic(torch.zeros(2, 1), torch.tensor([[0.5], [-0.5]])).min(dim=0).values
    assert q[0] > q[1] + 2.0


def test_td_target_bootstraps_from_the_final_observation_on_truncation_only():
    torch.manual_seed(1)
    config = SACConfig(hidden=(16, 16), gamma=0.9, init_alpha=0.3)
    agent = SACAgent(3, 2, config)
    final_obs, reset_obs = torch.tensor([0.5, -1.0, 2.0]), torch.tensor([0.0, 0.0, 0.0])
    batch = {
        "obs": torch.zeros(3, 3),
        "actions": torch.zeros(3, 2),
        "rewards": torch.tensor([1.0, 1.0, 1.0]),
        # row 0 truncated at the time limit, row 1 terminal, row 2 the same truncation given the wrong (reset) obs
        "next_obs": torch.stack([final_obs, final_obs, reset_obs]),
        "terminated": torch.tensor([0.0, 1.0, 0.0]),
    }
    torch.manual_seed(7)
    target = agent.td_target(batch)
    torch.manual_seed(7)
    with torch.no_grad():
        next_actions, log_prob = agent.actor.sample(batch["next_obs"])
        soft_value = agent.critic_target(batch["next_obs"], next_actions).min(dim=0).values - 0.3 * log_prob
    assert target[1] == 1.0  # terminal: the reward and nothing else
    torch.testing.assert_close(target[0], 1.0 + 0.9 * soft_value[0])
    assert abs(float(soft_value[0])) > 1e-3 and not torch.isclose(target[0], target[2])  # the final obs matters


class LineEnv(gym.Env):
    """A point on a line: ``p += 0.1 a``; terminal once ``p > 0.15``; observation ``(p, steps)``."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p, self.t = float(self.np_random.uniform(-0.05, 0.05)), 0
        return np.array([self.p, self.t], np.float32), {}

    def step(self, action):
        self.p += 0.1 * float(np.clip(action[0], -1, 1))
        self.t += 1
        return np.array([self.p, self.t], np.float32), self.p, self.p > 0.15, False, {}


def _line_vector_env(mode: AutoresetMode, num_envs: int = 3, limit: int = 5) -> gym.vector.VectorEnv:
    return gym.vector.SyncVectorEnv([lambda: gym.wrappers.TimeLimit(LineEnv(), limit) for _ in range(num_envs)],
                                    autoreset_mode=mode)


@pytest.mark.parametrize("mode", [AutoresetMode.DISABLED, AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_replay_holds_real_final_observations_and_terminal_flags_in_every_autoreset_mode(tmp_path, mode):
    config = OnlineTrainConfig(env_id="LineEnv", num_envs=3, total_env_steps=3 * 120, archive_envs=0,
                               sac=SACConfig(hidden=(8,), batch_size=8, buffer_size=1000, learning_starts=10**9))
    trainer = OnlineTrainer(config, tmp_path, device="cpu", env=_line_vector_env(mode), progress=False)
    trainer.start()
    trainer.train()
    trainer.close()
    rows = trainer.replay.ordered()
    obs, act, nxt, term, rew = rows["obs"], rows["actions"][:, 0], rows["next_obs"], rows["terminated"], rows["rewards"]
    assert 0 < len(obs) <= 360 and (len(obs) < 360) == (mode == AutoresetMode.NEXT_STEP)
    torch.testing.assert_close(nxt[:, 0], obs[:, 0] + 0.1 * act, atol=1e-6, rtol=0)  # the true successor
    torch.testing.assert_close(nxt[:, 1], obs[:, 1] + 1)  # never a next episode's first observation
    torch.testing.assert_close(rew, nxt[:, 0])
    assert torch.equal(term.bool(), nxt[:, 0] > 0.15)
    timeouts = (nxt[:, 1] == 5) & (nxt[:, 0] <= 0.15)
    assert timeouts.sum() > 5 and (term[timeouts] == 0).all()  # truncations are kept and bootstrap
    assert term.sum() > 5
