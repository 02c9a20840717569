"""What the Gymnasium MuJoCo runners (Hopper, Walker2d, HalfCheetah) share: reward for forward progress of
the root's x position over the env step, minus a quadratic control cost."""

from __future__ import annotations

from typing import Mapping

import torch

from evaluation.tasks.base import Sim, Task, TaskState, numpy_sum


class ForwardRunnerTask(Task):
    """A runner whose reward has ``forward_reward_weight * x_velocity - ctrl_cost_weight * |a|^2``."""

    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float

    def before_step(self, sim: Sim, state: TaskState) -> dict[str, torch.Tensor]:
        return {"x_position": sim.qpos[:, 0].clone()}

    def forward_and_ctrl(
        self, sim: Sim, action: torch.Tensor, before: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(x_velocity, forward_reward, ctrl_cost)``, each ``(nworld,)``, as the Gymnasium env computes them."""
        x_velocity = (sim.qpos[:, 0] - before["x_position"]) / self.dt
        return x_velocity, self.forward_reward_weight * x_velocity, self.ctrl_cost_weight * numpy_sum(
            torch.square(action))
