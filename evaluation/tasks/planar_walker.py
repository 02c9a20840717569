"""What Hopper-v5 and Walker2d-v5 share: uniform reset noise, clipped-velocity observation, healthy reward."""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from evaluation.tasks.base import ResetSample, Sim, Task, TaskState, Transition, numpy_sum


class PlanarWalkerTask(Task):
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

    def before_step(self, sim: Sim, state: TaskState) -> dict[str, torch.Tensor]:
        return {"x_position": sim.qpos[:, 0].clone()}

    def transition(
        self,
        sim: Sim,
        action: torch.Tensor,
        before: Mapping[str, torch.Tensor],
        state: TaskState,
        t: torch.Tensor,
    ) -> Transition:
        x_velocity = (sim.qpos[:, 0] - before["x_position"]) / self.dt
        healthy = self.is_healthy(sim)
        forward_reward = self.forward_reward_weight * x_velocity
        ctrl_cost = self.ctrl_cost_weight * numpy_sum(torch.square(action))
        reward = forward_reward + healthy.to(x_velocity.dtype) * self.healthy_reward - ctrl_cost
        return Transition(reward=reward, terminated=~healthy, success=self.no_success(reward), state=state)
