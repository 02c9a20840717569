"""AdroitHandPen-v1 (gymnasium-robotics 1.4.2 ``adroit_pen.py``) as batched functions of the simulator state.

Observation (45): ``[qpos[:-6], obj_pos, qvel[-6:], obj_orien, desired_orien, obj_pos - desired_pos,
obj_orien - desired_orien]`` with ``obj_pos = xpos[Object]``, ``desired_pos = site_xpos[eps_ball]``,
``obj_orien = (site_xpos[object_top] - site_xpos[object_bottom]) / pen_length`` and
``desired_orien = (site_xpos[target_top] - site_xpos[target_bottom]) / tar_length``, where
``reset_model`` measures ``pen_length``/``tar_length`` after ``set_state`` (per-episode constants).

Dense reward: ``-gd + sim + 10[gd < 0.075 and sim > 0.9] + 50[gd < 0.075 and sim > 0.95]
- 5[obj_z < 0.075]`` with ``gd = ||obj_pos - desired_pos||``, ``sim = obj_orien . desired_orien``;
sparse: ``10 if success else -0.1``. Success: ``gd < 0.075 and sim > 0.95``; never terminates (the
D4RL ``goal_failed`` termination is commented out in the env).

Reset: ``model.body_quat[target] = euler2quat([U(-1, 1), U(-1, 1), 0])``.

Episode length: ``AdroitHandPen-v1`` truncates at 200 steps; D4RL measured pen with 100-step
episodes. ``AdroitHandPen(max_episode_steps=D4RL_PEN_EPISODE_STEPS)`` runs that protocol.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from gymnasium_robotics.utils.rotations import euler2quat

from evaluation.tasks.adroit_common import AdroitTask, bonus, np_dot3, np_norm3
from evaluation.tasks.base import Sim, TaskState

__all__ = ["AdroitHandPen", "D4RL_PEN_EPISODE_STEPS"]

D4RL_PEN_EPISODE_STEPS = 100
"""Episode length of D4RL's pen datasets and reference scores."""


class AdroitHandPen(AdroitTask):
    """Rotate a pen in hand to a random target orientation.

    Args:
        reward_type: ``"dense"`` or ``"sparse"``.
        max_episode_steps: truncation; 200 as ``gym.make("AdroitHandPen-v1")``, or
            :data:`D4RL_PEN_EPISODE_STEPS` for D4RL's protocol.
    """

    dense_env_id = "AdroitHandPen-v1"
    sparse_env_id = "AdroitHandPenSparse-v1"
    env_id = dense_env_id
    xml_file = "adroit_pen.xml"
    batched_model_fields = ("body_quat",)

    def __init__(self, reward_type: str = "dense", max_episode_steps: int = 200) -> None:
        super().__init__(reward_type=reward_type)
        self.max_episode_steps = int(max_episode_steps)

    def _init_ids(self, model: mujoco.MjModel) -> None:
        obj = mujoco.mjtObj
        self.target_obj_body = self._id(obj.mjOBJ_BODY, "target")
        self.obj_body = self._id(obj.mjOBJ_BODY, "Object")
        self.eps_ball_site = self._id(obj.mjOBJ_SITE, "eps_ball")
        self.obj_t_site = self._id(obj.mjOBJ_SITE, "object_top")
        self.obj_b_site = self._id(obj.mjOBJ_SITE, "object_bottom")
        self.tar_t_site = self._id(obj.mjOBJ_SITE, "target_top")
        self.tar_b_site = self._id(obj.mjOBJ_SITE, "target_bottom")

    def sample_model_edits(self, rng: np.random.Generator) -> dict[str, dict[int, np.ndarray]]:
        desired_orien = np.zeros(3)
        desired_orien[0] = rng.uniform(low=-1, high=1)
        desired_orien[1] = rng.uniform(low=-1, high=1)
        return {"body_quat": {self.target_obj_body: euler2quat(desired_orien)}}

    def episode_constants(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
        pen_length = np.linalg.norm(data.site_xpos[self.obj_t_site] - data.site_xpos[self.obj_b_site])
        tar_length = np.linalg.norm(data.site_xpos[self.tar_t_site] - data.site_xpos[self.tar_b_site])
        return {"pen_length": np.asarray(pen_length), "tar_length": np.asarray(tar_length)}

    def _orientations(self, sim: Sim, state: TaskState) -> tuple[torch.Tensor, torch.Tensor]:
        site = sim.site_xpos
        pen_length = state["pen_length"].reshape(-1, 1).to(site.dtype)
        tar_length = state["tar_length"].reshape(-1, 1).to(site.dtype)
        obj_orien = (site[:, self.obj_t_site] - site[:, self.obj_b_site]) / pen_length
        desired_orien = (site[:, self.tar_t_site] - site[:, self.tar_b_site]) / tar_length
        return obj_orien, desired_orien

    def observation(self, sim: Sim, state: TaskState, t: torch.Tensor) -> torch.Tensor:
        self._ensure_ids()
        obj_pos = sim.xpos[:, self.obj_body]
        desired_pos = sim.site_xpos[:, self.eps_ball_site]
        obj_orien, desired_orien = self._orientations(sim, state)
        return torch.cat(
            [
                sim.qpos[:, :-6],
                obj_pos,
                sim.qvel[:, -6:],
                obj_orien,
                desired_orien,
                obj_pos - desired_pos,
                obj_orien - desired_orien,
            ],
            dim=1,
        )

    def _goal(self, sim: Sim, state: TaskState) -> tuple[torch.Tensor, torch.Tensor]:
        goal_distance = np_norm3(sim.xpos[:, self.obj_body] - sim.site_xpos[:, self.eps_ball_site])
        obj_orien, desired_orien = self._orientations(sim, state)
        return goal_distance, np_dot3(obj_orien, desired_orien)

    def success(self, sim: Sim, state: TaskState) -> torch.Tensor:
        goal_distance, orien_similarity = self._goal(sim, state)
        return (goal_distance < 0.075) & (orien_similarity > 0.95)

    def dense_reward(self, sim: Sim, state: TaskState) -> torch.Tensor:
        goal_distance, orien_similarity = self._goal(sim, state)
        close = goal_distance < 0.075
        reward = -goal_distance + orien_similarity
        reward = reward + bonus(close & (orien_similarity > 0.9), 10.0, reward)
        reward = reward + bonus(close & (orien_similarity > 0.95), 50.0, reward)
        reward = reward - bonus(sim.xpos[:, self.obj_body, 2] < 0.075, 5.0, reward)
        return reward
