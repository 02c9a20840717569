"""Hopper-v5 (``gymnasium/envs/mujoco/hopper_v5.py``) as batched functions of the simulator state."""

from __future__ import annotations

import torch

from evaluation.tasks.base import Sim, WarpSizes
from evaluation.tasks.planar_walker import PlanarWalkerTask


class Hopper(PlanarWalkerTask):
    """One-legged hopper: reward forward velocity, stay healthy, pay a small control cost."""

    env_id = "Hopper-v5"
    max_episode_steps = 1000
    warp_sizes = WarpSizes(nconmax=48, njmax=64)

    healthy_state_range = (-100.0, 100.0)
    healthy_z_range = (0.7, float("inf"))
    healthy_angle_range = (-0.2, 0.2)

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
