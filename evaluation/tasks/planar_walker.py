"""What Hopper-v5 and Walker2d-v5 share: uniform reset noise, clipped-velocity observation, healthy reward."""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from evaluation.tasks.base import ResetSample, Sim, TaskState, Transition
from evaluation.tasks.forward_runner import ForwardRunnerTask


class PlanarWalkerTask(ForwardRunnerTask):
    """A planar runner that terminates when unhealthy; subclasses define :meth:`is_healthy`."""

    forward_reward_weight = 1.0
    ctrl_cost_weight = 1e-3
    healthy_reward = 1.0
    reset_noise_scale = 5e-3

    def reset_model(self, rng: np.random.Generator) -> ResetSample:
        env = self.reference_env.unwrapped
        low, high = -self.reset_noise_scale, self.reset_noise_scale
        qpos = env.init_qpos + rng.uniform(low=low, high=high, size=env.model.nq)
        qvel = env.init_qvel + rng.uniform(low=low, high=high, size=env.model.nv)
        return ResetSample(qpos=qpos, qvel=qvel)

    def is_healthy(self, sim: Sim) -> torch.Tensor:
        """``(nworld,)`` bool: the env's ``is_healthy``."""
        raise NotImplementedError

    def observation(self, sim: Sim, state: TaskState, t: torch.Tensor) -> torch.Tensor:
        position = sim.qpos[:, 1:]
        velocity = torch.clamp(sim.qvel, -10.0, 10.0)
        return torch.cat((position, velocity), dim=1)

    def transition(
        self,
        sim: Sim,
        action: torch.Tensor,
        before: Mapping[str, torch.Tensor],
        state: TaskState,
        t: torch.Tensor,
    ) -> Transition:
        x_velocity, forward_reward, ctrl_cost = self.forward_and_ctrl(sim, action, before)
        healthy = self.is_healthy(sim)
        reward = forward_reward + healthy.to(x_velocity.dtype) * self.healthy_reward - ctrl_cost
        return Transition(reward=reward, terminated=~healthy, success=self.no_success(reward), state=state)
