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

Tasks: ``tasks_to_complete`` defaults to D4RL's four (:data:`D4RL_KITCHEN_TASKS`: microwave, kettle, light
switch, slide cabinet), i.e. ``gym.make("FrankaKitchen-v1", tasks_to_complete=[those four])``, the env our
kitchen datasets were recorded from and the one D4RL's 0..4 kitchen score counts. A bare
``gym.make("FrankaKitchen-v1")`` has all seven (:data:`KITCHEN_TASKS`); pass them explicitly for that env,
whose results carry no D4RL score (:meth:`FrankaKitchen.d4rl_inapplicable_reason`).

Dict observation (:meth:`FrankaKitchen.observation_dict`, for policies trained on the flattened Dict):
``{"observation": the 59 above, "achieved_goal": {task: q[idx]} (noise-free), "desired_goal": {task: goal}}``
with one entry per task of ``tasks_to_complete``, as the env's ``_get_obs`` builds it.
"""

from __future__ import annotations

import copy
from typing import Any, Mapping, Sequence

import gymnasium as gym
import mujoco
import numpy as np
import torch

from evaluation.tasks.base import ResetSample, Sim, Task, TaskState, Transition, WarpSizes

__all__ = ["D4RL_KITCHEN_TASKS", "FrankaKitchen", "KITCHEN_TASKS"]

KITCHEN_TASKS: tuple[str, ...] = (
    "bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet", "microwave", "kettle",
)  # fmt: skip
"""The env's tasks, in ``OBS_ELEMENT_GOALS`` order (state masks use this order); a bare
``gym.make("FrankaKitchen-v1")`` sets all of them."""

D4RL_KITCHEN_TASKS: tuple[str, ...] = ("microwave", "kettle", "light switch", "slide cabinet")
"""D4RL's kitchen tasks, in D4RL's order: its 0..4 score counts these, and the task's default."""

_TASK_ORDER = D4RL_KITCHEN_TASKS + tuple(t for t in KITCHEN_TASKS if t not in D4RL_KITCHEN_TASKS)
"""The order tasks inferred from an observation layout are listed in (D4RL's four first)."""

_ROBOT_DOF = 9
_OBS_DIM = 59


class FrankaKitchen(Task):
    """Franka arm in a kitchen; reward 1 per task of ``tasks_to_complete`` solved.

    Args:
        tasks_to_complete: the ``gym.make`` kwarg, tasks from :data:`KITCHEN_TASKS`; default
            :data:`D4RL_KITCHEN_TASKS` (microwave, kettle, light switch, slide cabinet), the env of the
            D4RL score and of our kitchen datasets. Pass :data:`KITCHEN_TASKS` for a bare
            ``gym.make("FrankaKitchen-v1")``.

    Raises:
        ValueError: an unknown or empty task list (or a single string instead of a list).
    """

    env_id = "FrankaKitchen-v1"
    max_episode_steps = 280
    env_kwarg_names = ("tasks_to_complete",)
    warp_sizes = WarpSizes(nconmax=64, njmax=256)

    def __init__(self, tasks_to_complete: Sequence[str] | None = None) -> None:
        if tasks_to_complete is None:
            tasks_to_complete = D4RL_KITCHEN_TASKS
        if isinstance(tasks_to_complete, (str, bytes)) or not isinstance(tasks_to_complete, Sequence):
            raise ValueError(f"tasks_to_complete must be a list of task names, got {tasks_to_complete!r}")
        unknown = [task for task in tasks_to_complete if task not in KITCHEN_TASKS]
        if unknown:
            raise ValueError(f"unknown kitchen tasks {unknown}; known: {list(KITCHEN_TASKS)}")
        if not tasks_to_complete:
            raise ValueError(f"tasks_to_complete is empty; choose tasks from {list(KITCHEN_TASKS)}")
        self.make_kwargs = {"tasks_to_complete": list(tasks_to_complete)}
        self.tasks: tuple[str, ...] = tuple(dict.fromkeys(tasks_to_complete))
        """The env's goal tasks in its order (``tasks_to_complete`` without repeats)."""
        self._consts: dict[str, Any] | None = None

    def config_key(self) -> frozenset[str]:
        """The set of tasks: the env does not depend on their order."""
        return frozenset(self.tasks)

    @classmethod
    def env_kwargs_for_observation(cls, leaves: Sequence[tuple[tuple[str, ...], tuple[int, ...]]]) -> dict[str, Any]:
        """``{"tasks_to_complete": [...]}`` for the tasks under ``achieved_goal``/``desired_goal`` (D4RL's
        four first, in D4RL's order); ``{}`` when the leaves name none."""
        named = {path[1] for path, _ in leaves if len(path) == 2 and path[0] in ("achieved_goal", "desired_goal")}
        if not named:
            return {}
        known = [task for task in _TASK_ORDER if task in named]
        return {"tasks_to_complete": known + sorted(named - set(known))}

    def d4rl_inapplicable_reason(self) -> str | None:
        """A reason unless the tasks are exactly D4RL's four."""
        if set(self.tasks) == set(D4RL_KITCHEN_TASKS):
            return None
        return (f"D4RL's kitchen score counts tasks completed out of {', '.join(D4RL_KITCHEN_TASKS)} (0..4); this "
                f"evaluation's tasks_to_complete is {list(self.tasks)}, so no D4RL-normalised score is reported")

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

    def flat_env_observation(self, observation: Any) -> Any:
        """The ``"observation"`` entry of the env's ``Dict`` observation (one or a batch)."""
        return observation["observation"]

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

    def observation_dict(
        self, sim: Sim, state: TaskState, t: torch.Tensor, observation: torch.Tensor
    ) -> dict[str, Any]:
        """The env's ``Dict`` observation: ``observation`` (the flat 59), ``achieved_goal`` (each task's
        noise-free ``q[idx]``) and ``desired_goal`` (its goal), per task in the env's order."""
        c = self._constants()
        qpos = sim.qpos
        nworld = qpos.shape[0]
        achieved: dict[str, torch.Tensor] = {}
        desired: dict[str, torch.Tensor] = {}
        for task in self.tasks:
            k = KITCHEN_TASKS.index(task)
            achieved[task] = qpos[:, self.device_constant(c["indices"][k], qpos.device)]
            desired[task] = self.device_constant(c["goals"][k], qpos.device, qpos.dtype).repeat(nworld, 1)
        return {"observation": observation, "achieved_goal": achieved, "desired_goal": desired}

    def action_to_ctrl(
        self, action: torch.Tensor, sim: Sim, state: TaskState, t: torch.Tensor
    ) -> torch.Tensor:
        """The env's velocity controller: target = last noisy robot qpos + clipped velocity * dt."""
        c = self._constants()
        device = action.device
        a = torch.clamp(action, -1.0, 1.0).to(torch.float64)
        vel = self.device_constant(c["act_mid"], device) + a * self.device_constant(c["act_rng"], device)
        vel_bound = self.device_constant(c["vel_bound"], device)
        vel = torch.clamp(vel, vel_bound[:, 0], vel_bound[:, 1])
        noise = self._noise_row(state, t)[:, :_ROBOT_DOF].to(torch.float64)
        last_robot_qpos = sim.qpos[:, :_ROBOT_DOF].to(torch.float64) + noise
        ctrl = last_robot_qpos + vel * self.dt
        pos_bound = self.device_constant(c["pos_bound"], device)
        return torch.clamp(ctrl, pos_bound[:, 0], pos_bound[:, 1])

    def task_distances(self, sim: Sim) -> torch.Tensor:
        """``(nworld, 7)`` distance of each task's joints to its goal (noise-free qpos)."""
        c = self._constants()
        cols = []
        for idx, goal in zip(c["indices"], c["goals"]):
            qpos = sim.qpos
            diff = qpos[:, self.device_constant(idx, qpos.device)] - self.device_constant(goal, qpos.device, qpos.dtype)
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
