"""Walker2d-v5 (``gymnasium/envs/mujoco/walker2d_v5.py``) as batched functions of the simulator state."""

from __future__ import annotations

import torch

from evaluation.tasks.base import Sim, WarpSizes
from evaluation.tasks.planar_walker import PlanarWalkerTask


class Walker2d(PlanarWalkerTask):
    """Two-legged planar walker: reward forward velocity, stay upright, pay a small control cost."""

    env_id = "Walker2d-v5"
    max_episode_steps = 1000
    warp_sizes = WarpSizes(nconmax=48, njmax=64)

    healthy_z_range = (0.8, 2.0)
    healthy_angle_range = (-1.0, 1.0)

    def is_healthy(self, sim: Sim) -> torch.Tensor:
        """Strict range tests on the torso height and angle (no state-range test in v5)."""
        z, angle = sim.qpos[:, 1], sim.qpos[:, 2]
        min_z, max_z = self.healthy_z_range
        min_angle, max_angle = self.healthy_angle_range
        healthy_z = (min_z < z) & (z < max_z)
        healthy_angle = (min_angle < angle) & (angle < max_angle)
        return healthy_z & healthy_angle
