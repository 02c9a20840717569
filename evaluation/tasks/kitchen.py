"""FrankaKitchen-v1 (gymnasium-robotics 1.4.2 ``kitchen_env.py`` + ``franka_env.py``) as batched functions.

Simulation: ``frame_skip = 40`` substeps of 2 ms (dt 0.08), truncated at 280 steps.

Observation (the ``"observation"`` entry of the env's dict observation, 59):
``[q[:9] + n1, v[:9] + n2, q[9:] + n3, v[9:] + n4]`` with
``n1 = 0.01 * pos_amp[:9] * U``, ``n2 = 0.01 * vel_amp[:9] * U``, ``n3 = 0.0005 * pos_amp[8:] * U`` (21; the
env's off-by-one slice), ``n4 = 0.0005 * vel_amp[9:] * U`` (20). All 59 uniforms come from
``robot_env.np_random`` in that order, at reset and at every step; a reset draws the whole episode's
stream at once (``uniform(-1, 1, (1 + 280) * 59)`` yields the same numbers as the sequential calls).

Action -> ctrl (stateful, the env's velocity controller): ``vel = 0 + clip(a, -1, 1) * 2``, clipped to
the velocity bounds; ``ctrl = last_robot_qpos + vel * dt`` where ``last_robot_qpos`` is the *noisy*
robot qpos of the previous observation; clipped to the position bounds.

Reward: the number of tasks still to complete whose ``||q[idx] - goal|| < 0.3`` at this step; they are
then removed (``remove_task_when_completed``). ``terminated``: every task completed at least once
(``terminate_on_tasks_completed``). Success: the same, all tasks completed.
"""

from __future__ import annotations

import copy
from typing import Any, Mapping, Sequence

import gymnasium as gym
import mujoco
import numpy as np
import torch

from evaluation.tasks.base import ResetSample, Sim, Task, TaskState, Transition, WarpSizes

__all__ = ["FrankaKitchen", "KITCHEN_TASKS"]

KITCHEN_TASKS: tuple[str, ...] = (
    "bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet", "microwave", "kettle",
)  # fmt: skip
"""The env's tasks, in ``OBS_ELEMENT_GOALS`` order (state masks use this order)."""

_ROBOT_DOF = 9
_OBS_DIM = 59


class FrankaKitchen(Task):
    """Franka arm in a kitchen; reward 1 per task (burner, switch, cabinets, microwave, kettle) solved.

    Args:
        tasks_to_complete: subset of :data:`KITCHEN_TASKS` (``gym.make`` kwarg); all seven by default.
    """

    env_id = "FrankaKitchen-v1"
    max_episode_steps = 280
    warp_sizes = WarpSizes(nconmax=64, njmax=256)

    def __init__(self, tasks_to_complete: Sequence[str] | None = None) -> None:
        if tasks_to_complete is not None:
            unknown = set(tasks_to_complete) - set(KITCHEN_TASKS)
            if unknown:
                raise ValueError(f"unknown kitchen tasks {sorted(unknown)}; known: {KITCHEN_TASKS}")
            self.make_kwargs = {"tasks_to_complete": list(tasks_to_complete)}
        self._consts: dict[str, Any] | None = None

    # ---- the Gymnasium side -------------------------------------------------------------------

    def make_env(self, **kwargs: Any) -> gym.Env:
        """``gym.make("FrankaKitchen-v1")`` after :func:`yoeo_policies.compat.patch_gymnasium_robotics_kitchen`."""
        from yoeo_policies.compat import patch_gymnasium_robotics_kitchen

        patch_gymnasium_robotics_kitchen()
        return super().make_env(**kwargs)

    @property
    def frame_skip(self) -> int:
        return int(self.reference_env.unwrapped.robot_env.frame_skip)

    @property
    def observation_space(self) -> gym.spaces.Box:
        """The ``"observation"`` entry of the env's ``Dict`` observation space."""
        return self.reference_env.observation_space["observation"]

    def info_success(self, info: Mapping[str, Any]) -> bool:
        return len(info.get("tasks_to_complete", [None])) == 0

    def warp_mj_model(self) -> mujoco.MjModel:
        """The env model with MuJoCo Warp told to use the primitive box-box collider, as C does."""
        model = copy.copy(self.mj_model)
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)
        return model

    def _constants(self) -> dict[str, Any]:
        if self._consts is None:
            from gymnasium_robotics.envs.franka_kitchen.kitchen_env import (
                BONUS_THRESH,
                OBS_ELEMENT_GOALS,
                OBS_ELEMENT_INDICES,
            )

            env = self.reference_env.unwrapped
            robot = env.robot_env
            names = [n for n in robot.model_names.joint_names if n.startswith("robot")]
            qadr = [int(env.model.jnt_qposadr[env.model.joint(n).id]) for n in names]
            vadr = [int(env.model.jnt_dofadr[env.model.joint(n).id]) for n in names]
            if qadr != list(range(_ROBOT_DOF)) or vadr != list(range(_ROBOT_DOF)):
                raise AssertionError("robot joints are expected to be qpos[:9] / qvel[:9]")
            active = [task in env.goal for task in KITCHEN_TASKS]
            noise_scale = np.concatenate(
                [
                    robot.robot_noise_ratio * robot.robot_pos_noise_amp[:9],
                    robot.robot_noise_ratio * robot.robot_vel_noise_amp[:9],
                    env.object_noise_ratio * robot.robot_pos_noise_amp[8:],
                    env.object_noise_ratio * robot.robot_vel_noise_amp[9:],
                ]
            )
            if noise_scale.shape != (_OBS_DIM,):
                raise AssertionError(f"expected {_OBS_DIM} noise amplitudes, got {noise_scale.shape}")
            self._consts = {
                "init_qpos": np.array(robot.init_qpos, dtype=np.float64),
                "noise_scale": noise_scale,
                "indices": [OBS_ELEMENT_INDICES[task] for task in KITCHEN_TASKS],
                "goals": [torch.from_numpy(OBS_ELEMENT_GOALS[task].copy()) for task in KITCHEN_TASKS],
                "active": torch.tensor(active),
                "thresh": float(BONUS_THRESH),
                "act_mid": torch.from_numpy(robot.act_mid.copy()),
                "act_rng": torch.from_numpy(robot.act_rng.copy()),
                "vel_bound": torch.from_numpy(robot.robot_vel_bound[:9].copy()),
                "pos_bound": torch.from_numpy(robot.robot_pos_bound[:9].copy()),
            }
        return self._consts

    @property
    def obs_dim(self) -> int:
        return _OBS_DIM

    # ---- reset --------------------------------------------------------------------------------

    def reset_model(self, rng: np.random.Generator) -> ResetSample:
        """Deterministic state; the episode's observation noise drawn up front from ``rng``.

        ``extras["obs_noise"]`` has shape ``(1 + max_episode_steps, 59)``: row ``t`` is the scaled
        noise added to the observation after ``t`` steps (row 0: the reset observation).
        """
        c = self._constants()
        nrow = 1 + self.max_episode_steps
        uniform = rng.uniform(low=-1.0, high=1.0, size=(nrow, _OBS_DIM))
        noise = c["noise_scale"] * uniform
        qvel = np.zeros(self.mj_model.nv)
        return ResetSample(qpos=c["init_qpos"].copy(), qvel=qvel, extras={"obs_noise": noise})

    def initial_state(self, sim: Sim, extras: Mapping[str, torch.Tensor]) -> TaskState:
        """``obs_noise`` plus the per-world ``remaining`` and ``completed`` task masks ``(nworld, 7)``."""
        c = self._constants()
        noise = extras["obs_noise"]
        nworld = noise.shape[0]
        remaining = c["active"].to(noise.device).expand(nworld, -1).clone()
        return {
            "obs_noise": noise,
            "remaining": remaining,
            "completed": torch.zeros_like(remaining),
        }

    # ---- batched functions --------------------------------------------------------------------

    @staticmethod
    def _noise_row(state: TaskState, t: torch.Tensor) -> torch.Tensor:
        noise = state["obs_noise"]
        row = torch.clamp(t, max=noise.shape[1] - 1).to(noise.device)
        return noise[torch.arange(noise.shape[0], device=noise.device), row]

    def observation(self, sim: Sim, state: TaskState, t: torch.Tensor) -> torch.Tensor:
        noise = self._noise_row(state, t).to(sim.qpos.dtype)
        clean = torch.cat(
            [sim.qpos[:, :_ROBOT_DOF], sim.qvel[:, :_ROBOT_DOF], sim.qpos[:, _ROBOT_DOF:], sim.qvel[:, _ROBOT_DOF:]],
            dim=1,
        )
        return clean + noise

    def action_to_ctrl(
        self, action: torch.Tensor, sim: Sim, state: TaskState, t: torch.Tensor
    ) -> torch.Tensor:
        """The env's velocity controller: target = last noisy robot qpos + clipped velocity * dt."""
        c = self._constants()
        device = action.device
        a = torch.clamp(action, -1.0, 1.0).to(torch.float64)
        vel = c["act_mid"].to(device) + a * c["act_rng"].to(device)
        vel_bound = c["vel_bound"].to(device)
        vel = torch.clamp(vel, vel_bound[:, 0], vel_bound[:, 1])
        noise = self._noise_row(state, t)[:, :_ROBOT_DOF].to(torch.float64)
        last_robot_qpos = sim.qpos[:, :_ROBOT_DOF].to(torch.float64) + noise
        ctrl = last_robot_qpos + vel * self.dt
        pos_bound = c["pos_bound"].to(device)
        return torch.clamp(ctrl, pos_bound[:, 0], pos_bound[:, 1])

    def task_distances(self, sim: Sim) -> torch.Tensor:
        """``(nworld, 7)`` distance of each task's joints to its goal (noise-free qpos)."""
        c = self._constants()
        cols = []
        for idx, goal in zip(c["indices"], c["goals"]):
            diff = sim.qpos[:, idx] - goal.to(device=sim.qpos.device, dtype=sim.qpos.dtype)
            cols.append(torch.linalg.vector_norm(diff, dim=1))
        return torch.stack(cols, dim=1)

    def transition(
        self,
        sim: Sim,
        action: torch.Tensor,
        before: Mapping[str, torch.Tensor],
        state: TaskState,
        t: torch.Tensor,
    ) -> Transition:
        c = self._constants()
        close = self.task_distances(sim) < c["thresh"]
        step_completions = close & state["remaining"]
        reward = step_completions.sum(dim=1).to(sim.qpos.dtype)
        remaining = state["remaining"] & ~step_completions
        completed = state["completed"] | step_completions
        done = completed.sum(dim=1) == c["active"].sum()
        new_state = {"obs_noise": state["obs_noise"], "remaining": remaining, "completed": completed}
        return Transition(reward=reward, terminated=done, success=done, state=new_state)
