"""HalfCheetah-v5 (``gymnasium/envs/mujoco/half_cheetah_v5.py``) as batched functions of the simulator state."""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from evaluation.tasks.base import ResetSample, Sim, TaskState, Transition, WarpSizes
from evaluation.tasks.forward_runner import ForwardRunnerTask


class HalfCheetah(ForwardRunnerTask):
    """Planar cheetah: reward forward velocity, pay a control cost; never terminates."""

    env_id = "HalfCheetah-v5"
    max_episode_steps = 1000
    warp_sizes = WarpSizes(nconmax=48, njmax=64)

    forward_reward_weight = 1.0
    ctrl_cost_weight = 0.1
    reset_noise_scale = 0.1

    def reset_model(self, rng: np.random.Generator) -> ResetSample:
        env = self.reference_env.unwrapped
        low, high = -self.reset_noise_scale, self.reset_noise_scale
        qpos = env.init_qpos + rng.uniform(low=low, high=high, size=env.model.nq)
        qvel = env.init_qvel + self.reset_noise_scale * rng.standard_normal(env.model.nv)
        return ResetSample(qpos=qpos, qvel=qvel)

    def observation(self, sim: Sim, state: TaskState, t: torch.Tensor) -> torch.Tensor:
        return torch.cat((sim.qpos[:, 1:], sim.qvel), dim=1)

    def transition(
        self,
        sim: Sim,
        action: torch.Tensor,
        before: Mapping[str, torch.Tensor],
        state: TaskState,
        t: torch.Tensor,
    ) -> Transition:
        _, forward_reward, ctrl_cost = self.forward_and_ctrl(sim, action, before)
        reward = forward_reward - ctrl_cost
        terminated = torch.zeros_like(reward, dtype=torch.bool)
        return Transition(reward=reward, terminated=terminated, success=terminated.clone(), state=state)
