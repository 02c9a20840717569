"""Hopper-v5 (``gymnasium/envs/mujoco/hopper_v5.py``) as batched functions of the simulator state."""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from evaluation.tasks.base import ResetSample, Sim, Task, TaskState, Transition, WarpSizes, numpy_sum


class Hopper(Task):
    """One-legged hopper: reward forward velocity, stay healthy, pay a small control cost."""

    env_id = "Hopper-v5"
    max_episode_steps = 1000
    warp_sizes = WarpSizes(nconmax=48, njmax=64)

    forward_reward_weight = 1.0
    ctrl_cost_weight = 1e-3
    healthy_reward = 1.0
    healthy_state_range = (-100.0, 100.0)
    healthy_z_range = (0.7, float("inf"))
    healthy_angle_range = (-0.2, 0.2)
    reset_noise_scale = 5e-3

    def reset_model(self, rng: np.random.Generator) -> ResetSample:
        env = self.reference_env.unwrapped
        low, high = -self.reset_noise_scale, self.reset_noise_scale
        qpos = env.init_qpos + rng.uniform(low=low, high=high, size=env.model.nq)
        qvel = env.init_qvel + rng.uniform(low=low, high=high, size=env.model.nv)
        return ResetSample(qpos=qpos, qvel=qvel)

    def is_healthy(self, sim: Sim) -> torch.Tensor:
        """Strict range tests on the unclipped ``state_vector()[2:]``, the height and the angle."""
        z, angle = sim.qpos[:, 1], sim.qpos[:, 2]
        state = torch.cat((sim.qpos, sim.qvel), dim=1)[:, 2:]
        min_state, max_state = self.healthy_state_range
        min_z, max_z = self.healthy_z_range
        min_angle, max_angle = self.healthy_angle_range
        healthy_state = ((min_state < state) & (state < max_state)).all(dim=1)
        healthy_z = (min_z < z) & (z < max_z)
        healthy_angle = (min_angle < angle) & (angle < max_angle)
        return healthy_state & healthy_z & healthy_angle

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
