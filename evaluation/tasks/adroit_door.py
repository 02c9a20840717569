"""AdroitHandDoor-v1 (gymnasium-robotics 1.4.2 ``adroit_door.py``) as batched functions of the simulator state.

Observation (39): ``[qpos[1:-2], qpos[-1] (latch), qpos[door_hinge], palm, handle, palm - handle,
door_open]`` with ``palm = site_xpos[S_grasp]``, ``handle = site_xpos[S_handle]``,
``door_open = 1 if hinge > 1.0 else -1``.

Dense reward: ``0.1*||palm - handle|| - 0.1*(h - 1.57)^2 - 1e-5*sum(qvel^2) + 2[h > 0.2]
+ 8[h > 1.0] + 10[h > 1.35]`` (the ``+0.1`` distance sign is 1.4.2's; see its import warning);
sparse: ``10 if success else -0.1``. Success (``goal_achieved``): ``h >= 1.35``.

Reset: ``model.body_pos[frame] = (U(-0.3, -0.2), U(0.25, 0.35), U(0.252, 0.35))``.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from evaluation.tasks.adroit_common import AdroitTask, bonus, np_norm3
from evaluation.tasks.base import numpy_sum
from evaluation.tasks.base import Sim, TaskState

__all__ = ["AdroitHandDoor"]


class AdroitHandDoor(AdroitTask):
    """Open a door: undo the latch and swing the door open."""

    dense_env_id = "AdroitHandDoor-v1"
    sparse_env_id = "AdroitHandDoorSparse-v1"
    env_id = dense_env_id
    xml_file = "adroit_door.xml"
    batched_model_fields = ("body_pos",)

    def _init_ids(self, model: mujoco.MjModel) -> None:
        obj = mujoco.mjtObj
        self.door_hinge = int(model.jnt_dofadr[self._id(obj.mjOBJ_JOINT, "door_hinge")])
        self.grasp_site = self._id(obj.mjOBJ_SITE, "S_grasp")
        self.handle_site = self._id(obj.mjOBJ_SITE, "S_handle")
        self.door_body = self._id(obj.mjOBJ_BODY, "frame")

    def sample_model_edits(self, rng: np.random.Generator) -> dict[str, dict[int, np.ndarray]]:
        pos = np.empty(3)
        pos[0] = rng.uniform(low=-0.3, high=-0.2)
        pos[1] = rng.uniform(low=0.25, high=0.35)
        pos[2] = rng.uniform(low=0.252, high=0.35)
        return {"body_pos": {self.door_body: pos}}

    def observation(self, sim: Sim, state: TaskState, t: torch.Tensor) -> torch.Tensor:
        self._ensure_ids()
        qpos = sim.qpos
        door_pos = qpos[:, self.door_hinge : self.door_hinge + 1]
        palm = sim.site_xpos[:, self.grasp_site]
        handle = sim.site_xpos[:, self.handle_site]
        one = torch.ones_like(door_pos)
        door_open = torch.where(door_pos > 1.0, one, -one)
        return torch.cat(
            [qpos[:, 1:-2], qpos[:, -1:], door_pos, palm, handle, palm - handle, door_open], dim=1
        )

    def success(self, sim: Sim, state: TaskState) -> torch.Tensor:
        return sim.qpos[:, self.door_hinge] >= 1.35

    def dense_reward(self, sim: Sim, state: TaskState) -> torch.Tensor:
        goal_distance = sim.qpos[:, self.door_hinge]
        handle = sim.site_xpos[:, self.handle_site]
        palm = sim.site_xpos[:, self.grasp_site]
        reward = 0.1 * np_norm3(palm - handle)
        reward = reward + -0.1 * (goal_distance - 1.57) * (goal_distance - 1.57)
        reward = reward + -1e-5 * numpy_sum(sim.qvel**2)
        reward = reward + bonus(goal_distance > 0.2, 2.0, reward)
        reward = reward + bonus(goal_distance > 1.0, 8.0, reward)
        reward = reward + bonus(goal_distance > 1.35, 10.0, reward)
        return reward
