"""AdroitHandHammer-v1 (gymnasium-robotics 1.4.2 ``adroit_hammer.py``) as batched functions of the simulator state.

Observation (46): ``[qpos[:-6], clip(qvel, -1, 1)[-6:], palm, hammer_pos, quat2euler(hammer_quat),
nail, clip(sensordata[S_nail], -1, 1)]`` with ``palm = site_xpos[S_grasp]``,
``hammer = xpos/xquat[Object]``, ``nail = site_xpos[S_target]``. The env indexes ``sensordata``
with the sensor *id* of ``S_nail`` (every sensor here is 1-d, so id == address).

Dense reward: ``0.1*||palm - hammer|| - ||tool - nail|| - 10*||nail - goal|| - 1e-2*||qvel||
+ 2[hammer_z > 0.04 and tool_z > 0.04] + 25[gd < 0.02] + 75[gd < 0.01]`` with
``tool = site_xpos[tool]``, ``goal = site_xpos[nail_goal]``, ``gd = ||nail - goal||``;
sparse: ``10 if success else -0.1``. Success: ``gd < 0.01``.

Reset: ``model.body_pos[nail_board, 2] = U(0.1, 0.25)``.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from evaluation.tasks.adroit_common import AdroitTask, bonus, np_norm3, quat2euler
from evaluation.tasks.base import Sim, TaskState

__all__ = ["AdroitHandHammer"]


class AdroitHandHammer(AdroitTask):
    """Pick up a hammer and drive a nail into a board."""

    dense_env_id = "AdroitHandHammer-v1"
    sparse_env_id = "AdroitHandHammerSparse-v1"
    env_id = dense_env_id
    xml_file = "adroit_hammer.xml"
    batched_model_fields = ("body_pos",)

    def _init_ids(self, model: mujoco.MjModel) -> None:
        obj = mujoco.mjtObj
        self.target_obj_site = self._id(obj.mjOBJ_SITE, "S_target")
        self.grasp_site = self._id(obj.mjOBJ_SITE, "S_grasp")
        self.obj_body = self._id(obj.mjOBJ_BODY, "Object")
        self.tool_site = self._id(obj.mjOBJ_SITE, "tool")
        self.goal_site = self._id(obj.mjOBJ_SITE, "nail_goal")
        self.target_body = self._id(obj.mjOBJ_BODY, "nail_board")
        self.nail_sensor = self._id(obj.mjOBJ_SENSOR, "S_nail")

    def sample_model_edits(self, rng: np.random.Generator) -> dict[str, dict[int, np.ndarray]]:
        board_pos = np.array(self.mj_model.body_pos[self.target_body], dtype=np.float64)
        board_pos[2] = rng.uniform(low=0.1, high=0.25)
        return {"body_pos": {self.target_body: board_pos}}

    def observation(self, sim: Sim, state: TaskState, t: torch.Tensor) -> torch.Tensor:
        self._ensure_ids()
        qv = torch.clamp(sim.qvel, -1.0, 1.0)
        nail_impact = torch.clamp(sim.sensordata[:, self.nail_sensor : self.nail_sensor + 1], -1.0, 1.0)
        return torch.cat(
            [
                sim.qpos[:, :-6],
                qv[:, -6:],
                sim.site_xpos[:, self.grasp_site],
                sim.xpos[:, self.obj_body],
                quat2euler(sim.xquat[:, self.obj_body]),
                sim.site_xpos[:, self.target_obj_site],
                nail_impact,
            ],
            dim=1,
        )

    def _goal_distance(self, sim: Sim) -> torch.Tensor:
        return np_norm3(sim.site_xpos[:, self.target_obj_site] - sim.site_xpos[:, self.goal_site])

    def success(self, sim: Sim, state: TaskState) -> torch.Tensor:
        return self._goal_distance(sim) < 0.01

    def dense_reward(self, sim: Sim, state: TaskState) -> torch.Tensor:
        hamm_pos = sim.xpos[:, self.obj_body]
        palm_pos = sim.site_xpos[:, self.grasp_site]
        head_pos = sim.site_xpos[:, self.tool_site]
        nail_pos = sim.site_xpos[:, self.target_obj_site]
        goal_distance = self._goal_distance(sim)
        reward = 0.1 * np_norm3(palm_pos - hamm_pos)
        reward = reward - np_norm3(head_pos - nail_pos)
        reward = reward - 10 * goal_distance
        # np.linalg.norm of the 33-vector goes through BLAS ddot, whose summation order depends on
        # the CPU kernel: this term matches the env to an ulp or so, not bit for bit.
        reward = reward - 1e-2 * torch.linalg.vector_norm(sim.qvel, dim=1)
        lifted = (hamm_pos[:, 2] > 0.04) & (head_pos[:, 2] > 0.04)
        reward = reward + bonus(lifted, 2.0, reward)
        reward = reward + bonus(goal_distance < 0.020, 25.0, reward)
        reward = reward + bonus(goal_distance < 0.010, 75.0, reward)
        return reward
