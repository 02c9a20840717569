"""AdroitHandRelocate-v1 (gymnasium-robotics 1.4.2 ``adroit_relocate.py``) as batched functions of the simulator state.

Observation (39): ``[qpos[:-6], palm - obj, palm - target, obj - target]`` with
``palm = site_xpos[S_grasp]``, ``obj = xpos[Object]``, ``target = site_xpos[target]``.

Dense reward: ``0.1*||palm - obj||``; if ``obj_z > 0.04``: ``+1 - 0.5*||palm - target||
- 0.5*||obj - target||``; then ``+10[gd < 0.1] + 20[gd < 0.05]`` with ``gd = ||obj - target||``;
sparse: ``10 if success else -0.1``. Success: ``gd < 0.1``.

Reset (5 draws in this order): ``body_pos[Object, 0] = U(-0.15, 0.15)``,
``body_pos[Object, 1] = U(-0.15, 0.3)``, ``site_pos[target] = (U(-0.2, 0.2), U(-0.2, 0.2), U(0.15, 0.35))``.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from evaluation.tasks.adroit_common import AdroitTask, bonus, np_norm3
from evaluation.tasks.base import Sim, TaskState

__all__ = ["AdroitHandRelocate"]


class AdroitHandRelocate(AdroitTask):
    """Pick up a ball and move it to a randomly placed target."""

    dense_env_id = "AdroitHandRelocate-v1"
    sparse_env_id = "AdroitHandRelocateSparse-v1"
    env_id = dense_env_id
    xml_file = "adroit_relocate.xml"
    batched_model_fields = ("body_pos", "site_pos")

    def _init_ids(self, model: mujoco.MjModel) -> None:
        obj = mujoco.mjtObj
        self.target_obj_site = self._id(obj.mjOBJ_SITE, "target")
        self.grasp_site = self._id(obj.mjOBJ_SITE, "S_grasp")
        self.obj_body = self._id(obj.mjOBJ_BODY, "Object")

    def sample_model_edits(self, rng: np.random.Generator) -> dict[str, dict[int, np.ndarray]]:
        obj_pos = np.array(self.mj_model.body_pos[self.obj_body], dtype=np.float64)
        obj_pos[0] = rng.uniform(low=-0.15, high=0.15)
        obj_pos[1] = rng.uniform(low=-0.15, high=0.3)
        target_pos = np.empty(3)
        target_pos[0] = rng.uniform(low=-0.2, high=0.2)
        target_pos[1] = rng.uniform(low=-0.2, high=0.2)
        target_pos[2] = rng.uniform(low=0.15, high=0.35)
        return {"body_pos": {self.obj_body: obj_pos}, "site_pos": {self.target_obj_site: target_pos}}

    def observation(self, sim: Sim, state: TaskState, t: torch.Tensor) -> torch.Tensor:
        self._ensure_ids()
        obj_pos = sim.xpos[:, self.obj_body]
        palm_pos = sim.site_xpos[:, self.grasp_site]
        target_pos = sim.site_xpos[:, self.target_obj_site]
        return torch.cat(
            [sim.qpos[:, :-6], palm_pos - obj_pos, palm_pos - target_pos, obj_pos - target_pos], dim=1
        )

    def _goal_distance(self, sim: Sim) -> torch.Tensor:
        return np_norm3(sim.xpos[:, self.obj_body] - sim.site_xpos[:, self.target_obj_site])

    def success(self, sim: Sim, state: TaskState) -> torch.Tensor:
        return self._goal_distance(sim) < 0.1

    def dense_reward(self, sim: Sim, state: TaskState) -> torch.Tensor:
        obj_pos = sim.xpos[:, self.obj_body]
        palm_pos = sim.site_xpos[:, self.grasp_site]
        target_pos = sim.site_xpos[:, self.target_obj_site]
        goal_distance = self._goal_distance(sim)
        reward = 0.1 * np_norm3(palm_pos - obj_pos)
        lifted = reward + 1.0
        lifted = lifted + -0.5 * np_norm3(palm_pos - target_pos)
        lifted = lifted + -0.5 * np_norm3(obj_pos - target_pos)
        reward = torch.where(obj_pos[:, 2] > 0.04, lifted, reward)
        reward = reward + bonus(goal_distance < 0.1, 10.0, reward)
        reward = reward + bonus(goal_distance < 0.05, 20.0, reward)
        return reward
