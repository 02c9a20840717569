"""FrankaKitchen-v1 recipes after D4RL's kitchen datasets, driven by a scripted controller.

D4RL's kitchen data are human teleoperation demonstrations (relay-policy-learning), which this project does not
have. Here a scripted controller plays the demonstrator.

The controller (:class:`ScriptedKitchenController`) reads only the env's ``observation`` vector (noisy robot and
object joint positions) and the MuJoCo model. Every subtask is a short list of phases (approach, reach or contact,
grasp, move the object, release, retreat) whose waypoints are end-effector poses computed from the model when the
phase starts: the pose of the handle, kettle, switch or knob in the observed state, by forward kinematics on a
scratch ``MjData``. Poses become joint targets by inverse kinematics on the arm's site Jacobian (``mj_jacSite``):
a global Levenberg-Marquardt solve with restarts for each approach (ranked by distance to the joint limits, joint
travel, and for grasps the posture the following door or knob motion ends in), followed as a joint-space move that
is checked for collisions along the way and bent through a via pose when needed; damped least squares warm started
from the previous target for the Cartesian phases, whose clock slows down when a joint would have to move faster
than the arm can. While an object moves with the hand ("drive" phases) the hand keeps its pose in the frame of the
door, slide, switch or knob body while that body's joint is stepped to its goal. FrankaKitchen-v1's action is a
joint velocity: the env sets the position servo to ``last noisy qpos + 2 * action * dt``. The controller inverts
that mapping for a target ``q_des + lag * qdot_des + g(q_des) / kp + integral`` (servo lag ``damping / kp``,
gravity feed-forward from ``mj_rne``, a leaky integral for unmodelled loads such as the held kettle). After each
subtask it checks, from the observation, that the task's joints are in the env's completion region, and tries the
subtask once more otherwise.

Human-like variation (:class:`HumanNoise`, drawn per episode from the episode's own generator): a speed factor,
per-phase timing jitter and hesitations, random offsets of the approach and contact waypoints (none across the
fingers, where a grasp has millimetres to spare), random object goals (how far a door or slide is moved, where the
kettle is set down), and temporally correlated (AR(1)) Gaussian noise added to the actions. The recorded actions
are the executed ones (noisy, clipped to [-1, 1], float32).

Recipes (env ``tasks_to_complete`` = microwave, kettle, light switch, slide cabinet, ``max_episode_steps`` 280; the
reward counts the target tasks newly completed; terminated when all four are done, truncated at 280):

* ``complete`` (:func:`generate_complete`): every episode performs the four targets in that order and terminates
  when the last is done (D4RL kitchen-complete).
* ``partial`` (:func:`generate_partial`): undirected episodes, each planning ``tasks_per_episode`` distinct tasks
  of ``task_pool`` in random order, never all four targets; a fraction ``full_sequence_fraction`` of the episodes
  plans the four targets in order instead, so that part of the data solves the task (D4RL kitchen-partial).
* ``mixed`` (:func:`generate_mixed`): undirected episodes only; none completes all four targets (D4RL
  kitchen-mixed, which D4RL scored on microwave, kettle, bottom burner and light switch; here all three datasets
  use the four targets above).

Kept demonstrations are curated as a demonstration set is: one planning the targets must complete exactly them, in
order; an undirected one must complete a prefix of its plan (it may run out of time) and nothing else (any of the
seven tasks, by the env's test on the noise-free state). Others are discarded and the episode is redone from a new
seed (counted in the metadata). Episodes that do not terminate run to the env's truncation (the demonstrator holds
still after its last task). The last episode is cut to the size (neither terminal nor truncated). Observations are
the env's dict observations flattened by :class:`~yoeo_policies.data.adapters.DictFlattenAdapter` (keys sorted:
``achieved_goal``, ``desired_goal``, ``observation``; 81 numbers); its description is in the data's ``adapter``
and in the metadata.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import mujoco
import numpy as np
from tqdm.auto import tqdm

from ..data.adapters import DictFlattenAdapter
from ..data.episodes import Episode, EpisodeDataset
from .manifest import DatasetManifest

__all__ = [
    "ENV_ID",
    "SCRIPTED_TASKS",
    "TARGET_TASKS",
    "DemonstrationResult",
    "HumanNoise",
    "KitchenControllerError",
    "KitchenKinematics",
    "ScriptedKitchenController",
    "generate_complete",
    "generate_mixed",
    "generate_partial",
    "make_kitchen_env",
    "record_demonstration",
    "sample_task_plans",
    "task_completed",
]

ENV_ID = "FrankaKitchen-v1"

TARGET_TASKS: tuple[str, ...] = ("microwave", "kettle", "light switch", "slide cabinet")
"""The env's ``tasks_to_complete`` in every recipe, in D4RL's order."""

SCRIPTED_TASKS: tuple[str, ...] = TARGET_TASKS + ("bottom burner", "top burner")
"""Every task the controller performs: the four targets and the two burner knobs. FrankaKitchen-v1's seventh
task, the hinge cabinet, is left out: swinging its door 80 degrees open at the top of the arm's workspace needs
more than one grasp, and a single-grasp script completed it in only about two tries of three."""

_ARM = 7
_ROBOT = 9
_OPEN = 0.04  # finger joint position of an open gripper (each finger, m)
_CLOSED = 0.0
_UP = np.array([0.0, 0.0, 1.0])


class KitchenControllerError(RuntimeError):
    """The scripted controller met a state it cannot plan from (no inverse-kinematics solution)."""


# --------------------------------------------------------------------------------------------------- env


def make_kitchen_env(tasks_to_complete: Sequence[str] = TARGET_TASKS, max_episode_steps: int | None = None) -> Any:
    """``gym.make("FrankaKitchen-v1", tasks_to_complete=...)`` with the mujoco >= 3.12 joint-type patch applied."""
    import gymnasium as gym
    import gymnasium_robotics

    from ..compat import patch_gymnasium_robotics_kitchen

    patch_gymnasium_robotics_kitchen()
    gym.register_envs(gymnasium_robotics)
    kwargs: dict[str, Any] = {"tasks_to_complete": list(tasks_to_complete)}
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    return gym.make(ENV_ID, **kwargs)


def _kitchen_constants() -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], float]:
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    return OBS_ELEMENT_INDICES, OBS_ELEMENT_GOALS, float(BONUS_THRESH)


def task_completed(task: str, qpos: np.ndarray) -> bool:
    """The env's completion test for ``task`` on a full ``qpos`` (30): ``||qpos[idx] - goal|| < 0.3``."""
    indices, goals, thresh = _kitchen_constants()
    if task not in indices:
        raise ValueError(f"unknown kitchen task {task!r}; known: {sorted(indices)}")
    return bool(np.linalg.norm(np.asarray(qpos)[indices[task]] - goals[task]) < thresh)


def _check_tasks(tasks: Sequence[str], what: str) -> list[str]:
    tasks = list(tasks)
    unknown = [t for t in tasks if t not in SCRIPTED_TASKS]
    if unknown:
        raise ValueError(f"{what}: unknown task(s) {unknown}; the controller performs {list(SCRIPTED_TASKS)}")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"{what}: a task appears twice in {tasks}")
    return tasks


# --------------------------------------------------------------------------------------------------- geometry


def _rotvec(rotation: np.ndarray) -> np.ndarray:
    """Axis * angle of a rotation matrix."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=np.float64).ravel())
    out = np.zeros(3)
    mujoco.mju_quat2Vel(out, quat, 1.0)
    return out


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis * angle vector."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(rotvec, dtype=np.float64) / angle, angle)
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, quat)
    return out.reshape(3, 3)


def _frame(z_axis: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """Rotation whose z axis (the gripper's approach direction) is ``z_axis`` and whose x axis is closest to
    ``x_hint``; the y axis, along which the fingers close, follows."""
    z = np.asarray(z_axis, dtype=np.float64) / np.linalg.norm(z_axis)
    x = np.asarray(x_hint, dtype=np.float64) - z * float(np.dot(x_hint, z))
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _tilted(direction: np.ndarray, down_degrees: float) -> np.ndarray:
    """A horizontal ``direction`` pitched downward by ``down_degrees``."""
    side = np.cross(direction, _UP)
    return _rotation(side / np.linalg.norm(side) * -np.deg2rad(down_degrees)) @ direction


# --------------------------------------------------------------------------------------------------- kinematics


class KitchenKinematics:
    """Forward and inverse kinematics of the kitchen's Franka arm on scratch ``MjData`` (the env's data is untouched).

    Args:
        model: the env's ``MjModel``.
        pos_bound: the env's ``robot_pos_bound`` (``(nv, 2)``): the controller's position targets are clipped to it,
            so inverse kinematics keeps the arm inside it as well as inside the joint ranges.
    """

    SITE = "end_effector"

    def __init__(self, model: mujoco.MjModel, pos_bound: np.ndarray) -> None:
        self.model = model
        self._arm = mujoco.MjData(model)
        self._scene = mujoco.MjData(model)
        self._moved = mujoco.MjData(model)
        self._check = mujoco.MjData(model)
        robot_bodies = {i for i in range(model.nbody) if model.body(i).name.startswith("panda0_")}
        self._robot_geom = np.array([int(model.geom_bodyid[g]) in robot_bodies for g in range(model.ngeom)])
        self.site = int(model.site(self.SITE).id)
        bound = np.asarray(pos_bound, dtype=np.float64)[:_ARM]
        self.lower = np.maximum(model.jnt_range[:_ARM, 0], bound[:, 0]) + 0.02
        self.upper = np.minimum(model.jnt_range[:_ARM, 1], bound[:, 1]) - 0.02
        self.kp = model.actuator_gainprm[:_ROBOT, 0].copy()
        self.servo_lag = model.dof_damping[:_ROBOT] / self.kp
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    # ---- scene ------------------------------------------------------------------------------------

    def set_scene(self, qpos: np.ndarray) -> None:
        """Forward kinematics of the whole scene at ``qpos`` (30), read by :meth:`site_pos` and :meth:`body_pose`."""
        self._scene.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self._scene)

    @property
    def qpos(self) -> np.ndarray:
        """The scene's joint positions (a copy)."""
        return self._scene.qpos.copy()

    def site_pos(self, site: int) -> np.ndarray:
        """World position of site ``site`` in the scene."""
        return self._scene.site_xpos[site].copy()

    def body_pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation of body ``body`` in the scene."""
        return self._scene.xpos[body].copy(), self._scene.xmat[body].reshape(3, 3).copy()

    def body_pose_with(self, body: int, qpos_address: int, value: float) -> tuple[np.ndarray, np.ndarray]:
        """Pose of ``body`` in the scene with one joint coordinate replaced by ``value``."""
        self._moved.qpos[:] = self._scene.qpos
        self._moved.qpos[qpos_address] = value
        mujoco.mj_kinematics(self.model, self._moved)
        return self._moved.xpos[body].copy(), self._moved.xmat[body].reshape(3, 3).copy()

    # ---- arm --------------------------------------------------------------------------------------

    def ee_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """End-effector site position and rotation for arm joints ``q`` (7)."""
        self._arm.qpos[:_ARM] = q
        mujoco.mj_kinematics(self.model, self._arm)
        return self._arm.site_xpos[self.site].copy(), self._arm.site_xmat[self.site].reshape(3, 3).copy()

    def _error(self, q: np.ndarray, pos: np.ndarray, rot: np.ndarray, w_rot: float) -> np.ndarray:
        p, r = self.ee_pose(q)
        return np.concatenate([pos - p, w_rot * _rotvec(rot @ r.T)])

    def _jacobian(self, w_rot: float) -> np.ndarray:
        """The weighted site Jacobian at the arm posture of the last :meth:`ee_pose` call."""
        mujoco.mj_comPos(self.model, self._arm)
        mujoco.mj_jacSite(self.model, self._arm, self._jacp, self._jacr, self.site)
        return np.vstack([self._jacp[:, :_ARM], w_rot * self._jacr[:, :_ARM]])

    def track(self, q0: np.ndarray, pos: np.ndarray, rot: np.ndarray, iters: int = 15) -> np.ndarray:
        """Damped least squares from ``q0`` toward the pose; the first iteration also takes one small step away
        from the joint limits inside the pose task's null space (once per call, so a near-singular wrist does not
        spin along its redundant direction)."""
        w_rot, damping, avoid = 0.4, 0.03, 0.01
        mid, half = 0.5 * (self.lower + self.upper), 0.5 * (self.upper - self.lower)
        q = np.array(q0, dtype=np.float64)
        for k in range(iters):
            err = self._error(q, pos, rot, w_rot)
            if np.linalg.norm(err) < 2e-4 and k:
                break
            jac = self._jacobian(w_rot)
            jjt = jac @ jac.T + damping**2 * np.eye(6)
            step = jac.T @ np.linalg.solve(jjt, err)
            if k == 0:
                push = -avoid * ((q - mid) / half) ** 3
                step += push - jac.T @ np.linalg.solve(jjt, jac @ push)
            biggest = np.abs(step).max()
            if biggest > 0.25:
                step *= 0.25 / biggest
            q = np.clip(q + step, self.lower, self.upper)
        return q

    def solve(self, pos: np.ndarray, rot: np.ndarray, current: np.ndarray, restarts: int = 8,
              anchor: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """Global inverse kinematics: Levenberg-Marquardt from ``current`` (and ``anchor``) and from ``restarts``
        fixed random postures. Among the converged solutions the one that keeps away from the joint limits and
        moves least wins: least from ``current``, plus least to ``anchor`` when given (the posture a following
        motion ends in, so that the grasp posture suits the whole motion).

        Returns:
            the joints and their cost (0 for a solution far from the limits that does not move).

        Raises:
            KitchenControllerError: no start converged to the pose.
        """
        w_rot = 0.3
        rng = np.random.default_rng(0)  # fixed restarts: the plan is a function of the state only
        starts = [np.asarray(current, dtype=np.float64)]
        if anchor is not None:
            starts.append(np.asarray(anchor, dtype=np.float64))
        starts += [rng.uniform(self.lower, self.upper) for _ in range(restarts)]
        best, best_cost, best_err = None, np.inf, np.inf
        for start in starts:
            q = np.clip(start, self.lower, self.upper)
            err = self._error(q, pos, rot, w_rot)
            lam = 1e-2
            for _ in range(100):
                if np.linalg.norm(err) < 1e-5 or lam > 1e4:
                    break
                jac = self._jacobian(w_rot)
                trial = np.clip(q + np.linalg.solve(jac.T @ jac + lam * np.eye(_ARM), jac.T @ err),
                                self.lower, self.upper)
                trial_err = self._error(trial, pos, rot, w_rot)
                if np.linalg.norm(trial_err) < np.linalg.norm(err):
                    q, err, lam = trial, trial_err, max(lam * 0.5, 1e-6)
                else:
                    lam *= 4.0
                    self.ee_pose(q)  # the Jacobian is read at q
            residual = float(np.linalg.norm(err))
            margin = float(np.min(np.minimum(q - self.lower, self.upper - q) / (self.upper - self.lower)))
            travel = float(np.abs(q - starts[0]).max())
            if anchor is not None:
                travel += float(np.abs(q - anchor).max())
            cost = (residual if residual > 1e-3 else 0.0) * 100 + max(0.0, 0.15 - margin) + 0.3 * travel
            if cost < best_cost:
                best, best_cost, best_err = q, cost, residual
            if best_cost < 0.1:  # converged, clear of the limits, a short move: restarts will not do better
                break
        if best is None or best_err > 5e-3:
            raise KitchenControllerError(
                f"no inverse-kinematics solution for the end-effector pose at {np.round(pos, 3).tolist()} "
                f"(best residual {best_err:.3g})"
            )
        return best, best_cost

    def collides(self, q: np.ndarray, fingers: float) -> bool:
        """Whether the arm at ``q`` with both fingers at ``fingers`` penetrates the scene (or the kettle) by more
        than 2 mm."""
        model, d = self.model, self._check
        d.qpos[:] = self._scene.qpos
        d.qpos[:_ARM] = q
        d.qpos[_ARM:_ROBOT] = fingers
        mujoco.mj_kinematics(model, d)
        mujoco.mj_collision(model, d)
        for contact in d.contact[: d.ncon]:
            robot1 = self._robot_geom[contact.geom1]
            robot2 = self._robot_geom[contact.geom2]
            if robot1 != robot2 and contact.dist < -0.002:
                return True
        return False

    def gravity(self, q: np.ndarray, fingers: np.ndarray) -> np.ndarray:
        """Generalised gravity (and zero-velocity bias) forces on the robot joints (9) at ``q``."""
        d = self._arm
        d.qpos[:_ARM] = q
        d.qpos[_ARM:_ROBOT] = fingers
        d.qvel[:] = 0.0
        d.qacc[:] = 0.0
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        out = np.zeros(self.model.nv)
        mujoco.mj_rne(self.model, d, 0, out)
        return out[:_ROBOT]


# --------------------------------------------------------------------------------------------------- phases


def _profile(s: float) -> float:
    """Trapezoidal velocity profile (quarter-length ramps) as progress ``[0, 1] -> [0, 1]``; peak speed 4/3 of mean."""
    s = min(max(s, 0.0), 1.0)
    r = 0.25
    if s < r:
        return s * s / (2 * r * (1 - r))
    if s > 1 - r:
        return 1 - (1 - s) ** 2 / (2 * r * (1 - r))
    return (s - r / 2) / (1 - r)


_PEAK = 4.0 / 3.0


@dataclass
class _Context:
    """What phases read and write: the kinematics (scene at the current observation) and the commanded state."""

    kin: KitchenKinematics
    q_obs: np.ndarray  # observed arm joints (7)
    q_cmd: np.ndarray  # last commanded arm joints (7)
    step_limit: np.ndarray  # largest joint change per step the servo follows (7)
    speed: float  # the episode's speed factor

    def pose_cmd(self) -> tuple[np.ndarray, np.ndarray]:
        return self.kin.ee_pose(self.q_cmd)

    def ee_obs(self) -> np.ndarray:
        return self.kin.ee_pose(self.q_obs)[0]

    def joint_steps(self, q_from: np.ndarray, q_to: np.ndarray) -> int:
        """Steps a profiled joint move needs at the servo's speed limit (and the episode's speed)."""
        return max(1, math.ceil(_PEAK * float(np.max(np.abs(q_to - q_from) / self.step_limit)) / self.speed))


PoseFn = Callable[[_Context], tuple[np.ndarray, np.ndarray]]


class _Phase:
    """One segment of a subtask: joint targets and gripper command per step, and when it is over."""

    name: str = "phase"
    gripper: float = _OPEN

    def start(self, ctx: _Context) -> None:
        """Plan from the current state (called once, when the phase begins)."""

    def command(self, ctx: _Context, t: int) -> np.ndarray:
        """Arm joint targets at step ``t`` of the phase."""
        raise NotImplementedError

    def done(self, ctx: _Context, t: int) -> bool:
        """Whether the phase is over after ``t + 1`` steps."""
        raise NotImplementedError


class _JointMove(_Phase):
    """Move in joint space to the inverse-kinematics solution of a pose (large reconfigurations, approaches).

    The parallel gripper is symmetric, so the pose turned by half a turn about the approach axis is solved too
    and the cheaper solution is taken; the phases that follow keep the commanded orientation. When the straight
    joint-space line would sweep the arm through the scene, the move goes through a via pose instead: the start
    or the goal pulled back toward the robot, or raised (the first candidate whose two legs are clear).
    """

    _samples = 10  # collision checks along each leg
    rush = 1.3  # free-space moves are planned past the arm's speed: it then runs at full force (time-optimal)

    def __init__(self, name: str, pose: PoseFn, gripper: float, tol: float = 0.02, settle: float = 0.03,
                 patience: int = 25, then: PoseFn | None = None) -> None:
        self.name, self.pose, self.gripper, self.tol, self.patience = name, pose, gripper, tol, patience
        self.settle, self.then = settle, then

    def _clear(self, ctx: _Context, q_from: np.ndarray, q_to: np.ndarray) -> bool:
        return not any(ctx.kin.collides(q_from + s * (q_to - q_from), self.gripper)
                       for s in np.linspace(0.0, 1.0, self._samples + 1)[1:])

    def _via(self, ctx: _Context, q0: np.ndarray, q1: np.ndarray) -> list[np.ndarray]:
        p0, r0 = ctx.kin.ee_pose(q0)
        p1, r1 = ctx.kin.ee_pose(q1)
        back = np.array([0.0, -0.15, 0.0])
        up = np.array([0.0, 0.0, 0.12])
        middle = 0.5 * (p0 + p1)
        candidates = [(p1 + back, r1), (p0 + back, r0), (middle + back + up, r1), (middle + up, r1),
                      (p1 + 2 * back, r1)]
        for pos, rot in candidates:
            try:
                q_via, _ = ctx.kin.solve(pos, rot, q0, restarts=4)
            except KitchenControllerError:
                continue
            if ctx.kin.collides(q_via, self.gripper):
                continue
            if self._clear(ctx, q0, q_via) and self._clear(ctx, q_via, q1):
                return [q0, q_via, q1]
        return [q0, q1]

    def start(self, ctx: _Context) -> None:
        self.goal_pos, goal_rot = self.pose(ctx)
        q0 = ctx.q_cmd.copy()
        flip = np.diag([-1.0, -1.0, 1.0])
        solutions = []
        for flipped in (False, True):
            rot = goal_rot @ flip if flipped else goal_rot
            anchor = None
            if self.then is not None:
                # the posture the following motion (opening a door, turning a knob) ends in, for this flip
                end_pos, end_rot = self.then(ctx)
                try:
                    anchor, _ = ctx.kin.solve(end_pos, end_rot @ flip if flipped else end_rot, q0, restarts=4)
                except KitchenControllerError:
                    continue
            try:
                solutions.append(ctx.kin.solve(self.goal_pos, rot, q0, anchor=anchor))
            except KitchenControllerError:
                continue
        if not solutions:
            raise KitchenControllerError(f"{self.name}: the approach pose is out of reach")
        self.q1 = min(solutions, key=lambda s: s[1])[0]
        self.path = [q0, self.q1] if self._clear(ctx, q0, self.q1) else self._via(ctx, q0, self.q1)
        legs = [ctx.joint_steps(a, b) for a, b in zip(self.path[:-1], self.path[1:])]
        self.breaks = np.concatenate([[0.0], np.cumsum(legs) / np.sum(legs)])
        self.duration = max(1, math.ceil(sum(legs) / self.rush))

    def command(self, ctx: _Context, t: int) -> np.ndarray:
        s = _profile((t + 1) / self.duration)
        leg = min(int(np.searchsorted(self.breaks, s, side="right")) - 1, len(self.path) - 2)
        local = (s - self.breaks[leg]) / max(self.breaks[leg + 1] - self.breaks[leg], 1e-12)
        return self.path[leg] + min(local, 1.0) * (self.path[leg + 1] - self.path[leg])

    def done(self, ctx: _Context, t: int) -> bool:
        if t + 1 < self.duration:
            return False
        # settled in joint space too: a lagging wrist turns the fingers even when the position is right
        arrived = (np.linalg.norm(ctx.ee_obs() - self.goal_pos) < self.tol
                   and np.abs(ctx.q_obs - self.q1).max() < self.settle)
        return arrived or t + 1 >= self.duration + self.patience


class _TimedPath(_Phase):
    """A phase that follows a path of end-effector poses parameterised by profiled time.

    The clock slows down whenever the next pose would need a joint to move faster than the servo follows, so
    the hand stays on the path (a fast joint near a singularity, or a load) instead of lagging behind it.
    """

    duration: int = 1

    def start(self, ctx: _Context) -> None:
        self.clock = 0.0

    def pose_at(self, ctx: _Context, s: float) -> tuple[np.ndarray, np.ndarray]:
        """The pose at path progress ``s`` in ``[0, 1]``."""
        raise NotImplementedError

    def command(self, ctx: _Context, t: int) -> np.ndarray:
        self.elapsed = t + 1
        tick = 1.0
        for _ in range(4):
            clock = min(self.clock + tick, float(self.duration))
            q = ctx.kin.track(ctx.q_cmd, *self.pose_at(ctx, _profile(clock / self.duration)))
            ratio = float(np.max(np.abs(q - ctx.q_cmd) / ctx.step_limit))
            if ratio <= 1.0:
                break
            tick /= 1.1 * ratio
        self.clock = clock
        return q

    def at_end(self) -> bool:
        """The path is done, or the slowed clock has run three times over (a stuck hand gives up the attempt)."""
        return self.clock >= self.duration or getattr(self, "elapsed", 0) > 3 * self.duration + 30


class _CartesianMove(_TimedPath):
    """Move the end effector along a straight line (and a constant-axis rotation) to a pose."""

    def __init__(self, name: str, pose: PoseFn, gripper: float, speed: float, tol: float = 0.01,
                 patience: int = 15) -> None:
        self.name, self.pose, self.gripper = name, pose, gripper
        self.speed, self.tol, self.patience = speed, tol, patience

    def start(self, ctx: _Context) -> None:
        super().start(ctx)
        self.p0, self.r0 = ctx.pose_cmd()
        self.p1, r1 = self.pose(ctx)
        self.turn = _rotvec(r1 @ self.r0.T)
        cartesian = _PEAK * max(float(np.linalg.norm(self.p1 - self.p0)) / self.speed,
                                float(np.linalg.norm(self.turn)) / (4.0 * self.speed)) / ctx.speed
        self.duration = max(1, math.ceil(cartesian))
        self.waited = 0

    def pose_at(self, ctx: _Context, s: float) -> tuple[np.ndarray, np.ndarray]:
        return self.p0 + s * (self.p1 - self.p0), _rotation(s * self.turn) @ self.r0

    def done(self, ctx: _Context, t: int) -> bool:
        if not self.at_end():
            return False
        self.waited += 1
        return np.linalg.norm(ctx.ee_obs() - self.p1) < self.tol or self.waited > self.patience


class _Gripper(_Phase):
    """Hold the arm and open or close the fingers for a few steps."""

    def __init__(self, name: str, gripper: float, steps: int) -> None:
        self.name, self.gripper, self.steps = name, gripper, max(1, int(steps))

    def command(self, ctx: _Context, t: int) -> np.ndarray:
        return ctx.q_cmd

    def done(self, ctx: _Context, t: int) -> bool:
        return t + 1 >= self.steps


class _Hold(_Phase):
    """Keep still (a hesitation, or the rest after the last task); ``steps=None`` holds for ever."""

    def __init__(self, name: str, gripper: float | None, steps: int | None) -> None:
        self.name, self.steps = name, steps
        self._gripper = gripper

    def start(self, ctx: _Context) -> None:
        self.q = ctx.q_cmd.copy()

    def command(self, ctx: _Context, t: int) -> np.ndarray:
        return self.q

    def done(self, ctx: _Context, t: int) -> bool:
        return self.steps is not None and t + 1 >= self.steps


class _Drive(_TimedPath):
    """Move an articulated part with the hand: the hand keeps its pose in the part's body frame while the part's
    joint goes from its observed value to ``goal`` (a grasped handle or knob, or a pushed switch or slide).

    ``yaw_per_rad`` adds a rotation of the hand about the vertical per radian of joint travel: a vertical
    cylindrical handle turns inside the closed fingers, which keeps far-open door poses reachable.
    """

    def __init__(self, name: str, joint: int, body: int, goal: float, gripper: float, rate: float,
                 reached: Callable[[float], bool], yaw_per_rad: float = 0.0, turn_hand: bool = True,
                 patience: int = 15) -> None:
        self.name, self.joint, self.body, self.goal, self.gripper = name, joint, body, goal, gripper
        self.rate, self.reached, self.yaw_per_rad, self.patience = rate, reached, yaw_per_rad, patience
        self.turn_hand = turn_hand

    def start(self, ctx: _Context) -> None:
        super().start(ctx)
        kin = ctx.kin
        self.address = int(kin.model.jnt_qposadr[self.joint])
        self.value0 = float(kin.qpos[self.address])
        body_pos, body_rot = kin.body_pose(self.body)
        hand_pos, hand_rot = ctx.pose_cmd()
        self.local_pos = body_rot.T @ (hand_pos - body_pos)
        self.local_rot = body_rot.T @ hand_rot
        self.hand_rot = hand_rot
        self.duration = max(1, math.ceil(_PEAK * abs(self.goal - self.value0) / self.rate / ctx.speed))
        self.waited = 0

    def pose_at(self, ctx: _Context, s: float) -> tuple[np.ndarray, np.ndarray]:
        value = self.value0 + s * (self.goal - self.value0)
        body_pos, body_rot = ctx.kin.body_pose_with(self.body, self.address, value)
        if not self.turn_hand:  # a push: the contact point rides with the part, the hand keeps its orientation
            return body_pos + body_rot @ self.local_pos, self.hand_rot
        turn = _rotation(_UP * self.yaw_per_rad * abs(value - self.value0))
        return body_pos + body_rot @ self.local_pos, turn @ body_rot @ self.local_rot

    def done(self, ctx: _Context, t: int) -> bool:
        if not self.at_end():
            return False
        self.waited += 1
        return self.reached(float(ctx.kin.qpos[self.address])) or self.waited > self.patience


# --------------------------------------------------------------------------------------------------- variation


@dataclass(frozen=True)
class HumanNoise:
    """How one demonstration differs from the next, standing in for a human teleoperator (drawn per episode).

    :meth:`none` gives the nominal controller (no variation at all).
    """

    speed_range: tuple[float, float] = (0.9, 1.1)  # per-episode speed factor, uniform in this range
    phase_speed_std: float = 0.08  # per-phase multiplicative speed jitter (std, log scale)
    pause_probability: float = 0.06  # chance that a subtask phase starts with a hesitation
    pause_steps: tuple[int, int] = (1, 4)  # length of a hesitation, uniform integer in this range
    approach_offset: float = 0.012  # std (m, per axis) of the approach waypoints' offsets
    contact_offset: float = 0.003  # std (m, per axis) of grasp and contact points' offsets (clipped at 2 std)
    angle_jitter: float = 3.0  # std (degrees) of the approach directions' jitter
    goal_spread: float = 1.0  # scales each task's range of object goals (0: the nominal goals)
    action_std: float = 0.05  # std of the AR(1) noise added to every action (action units)
    action_correlation: float = 0.7  # AR(1) coefficient of that noise, per step

    def __post_init__(self) -> None:
        lo, hi = self.speed_range
        if not 0.3 <= lo <= hi <= 2.0:
            raise ValueError(f"speed_range must satisfy 0.3 <= low <= high <= 2, got {self.speed_range}")
        if not 0.0 <= self.pause_probability <= 1.0:
            raise ValueError(f"pause_probability must be in [0, 1], got {self.pause_probability}")
        if not 0 <= self.pause_steps[0] <= self.pause_steps[1]:
            raise ValueError(f"pause_steps must be 0 <= low <= high, got {self.pause_steps}")
        if not 0.0 <= self.action_correlation < 1.0:
            raise ValueError(f"action_correlation must be in [0, 1), got {self.action_correlation}")
        for name in ("phase_speed_std", "approach_offset", "contact_offset", "angle_jitter", "goal_spread",
                     "action_std"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def none(cls) -> "HumanNoise":
        """No variation: nominal speed, waypoints and goals, no hesitations, no action noise."""
        return cls(speed_range=(1.0, 1.0), phase_speed_std=0.0, pause_probability=0.0, pause_steps=(0, 0),
                   approach_offset=0.0, contact_offset=0.0, angle_jitter=0.0, goal_spread=0.0, action_std=0.0)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> "HumanNoise":
        """From manifest parameters (missing keys keep their defaults).

        Raises:
            ValueError: unknown keys or invalid values.
        """
        data = dict(data or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown noise setting(s) {unknown}; known: {sorted(known)}")
        for key in ("speed_range", "pause_steps"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class _Style:
    """One episode's draws from :class:`HumanNoise` (the episode's generator is the only source of randomness)."""

    def __init__(self, noise: HumanNoise, rng: np.random.Generator) -> None:
        self.noise, self.rng = noise, rng
        self.speed = float(rng.uniform(*noise.speed_range))

    def approach(self) -> np.ndarray:
        """An approach waypoint's offset."""
        return self.rng.normal(0.0, self.noise.approach_offset, 3) if self.noise.approach_offset else np.zeros(3)

    def contact(self) -> np.ndarray:
        """A grasp or contact point's offset."""
        sd = self.noise.contact_offset
        return np.clip(self.rng.normal(0.0, sd, 3), -2 * sd, 2 * sd) if sd else np.zeros(3)

    def angle(self) -> float:
        """A small angle (degrees)."""
        return float(self.rng.normal(0.0, self.noise.angle_jitter)) if self.noise.angle_jitter else 0.0

    def turn(self) -> np.ndarray:
        """A small random rotation (the jitter of an approach direction)."""
        sd = np.deg2rad(self.noise.angle_jitter)
        return _rotation(self.rng.normal(0.0, sd, 3)) if sd else np.eye(3)

    def goal(self, nominal: float, spread: float) -> float:
        return float(nominal + self.noise.goal_spread * spread * self.rng.uniform(-1.0, 1.0))

    def phase_speed(self) -> float:
        sd = self.noise.phase_speed_std
        return float(np.exp(self.rng.normal(0.0, sd))) if sd else 1.0

    def pause(self) -> int:
        if self.noise.pause_probability and self.rng.random() < self.noise.pause_probability:
            return int(self.rng.integers(self.noise.pause_steps[0], self.noise.pause_steps[1] + 1))
        return 0


# --------------------------------------------------------------------------------------------------- subtasks


@dataclass(frozen=True)
class _Ids:
    """Model ids the subtasks read."""

    model: mujoco.MjModel

    def body(self, name: str) -> int:
        return int(self.model.body(name).id)

    def site(self, name: str) -> int:
        return int(self.model.site(name).id)

    def joint(self, name: str) -> int:
        return int(self.model.joint(name).id)


def _along_fingers(offset: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """``offset`` without its component on the axis the fingers close on (``rot``'s y axis): a grasp has only
    millimetres to spare across the fingers, so the demonstrator's imprecision goes along them."""
    across = rot[:, 1]
    return offset - across * float(offset @ across)


def _carried(pose: PoseFn, body: int, joint: int, value: float, yaw_per_rad: float = 0.0) -> PoseFn:
    """``pose`` moved with ``body`` as its joint goes from the observed value to ``value`` (the hand's pose at the
    end of a :class:`_Drive` that starts at ``pose``)."""
    def end(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        pos, rot = pose(ctx)
        address = int(ctx.kin.model.jnt_qposadr[joint])
        now = float(ctx.kin.qpos[address])
        body_pos, body_rot = ctx.kin.body_pose(body)
        end_pos, end_rot = ctx.kin.body_pose_with(body, address, value)
        turn = _rotation(_UP * yaw_per_rad * abs(value - now))
        return end_pos + end_rot @ body_rot.T @ (pos - body_pos), turn @ end_rot @ body_rot.T @ rot
    return end


def _facing(direction: np.ndarray) -> np.ndarray:
    """The hand pointing horizontally along ``direction`` with its x axis up (fingers close horizontally)."""
    return _frame(direction, _UP)


def _retreat(distance: float) -> PoseFn:
    """Back off along the approach axis, keeping the orientation."""
    def pose(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        pos, rot = ctx.pose_cmd()
        return pos - distance * rot[:, 2], rot
    return pose


def _offset(delta: Callable[[_Context], np.ndarray]) -> PoseFn:
    """Translate the commanded pose by ``delta(ctx)``, keeping the orientation."""
    def pose(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        pos, rot = ctx.pose_cmd()
        return pos + delta(ctx), rot
    return pose


def _toward(target: PoseFn) -> PoseFn:
    """The position of ``target`` with the commanded orientation (after an approach chose the gripper's flip)."""
    def pose(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        return target(ctx)[0], ctx.pose_cmd()[1]
    return pose


def _microwave(ids: _Ids, style: _Style) -> list[_Phase]:
    # The handle is a vertical bar 0.108 m in front of the door; the hand grasps its upper part pitched down, its
    # approach along the door's inward normal, fingers across the bar. Opening swings the handle toward the robot.
    door, handle, joint = ids.body("microdoorroot"), ids.site("microhandle_site"), ids.joint("microwave")
    height = 0.09 + float(np.clip(style.rng.normal(0.0, 5 * style.noise.contact_offset), -0.03, 0.03))
    pitch = 25.0 + style.angle()
    contact, far = style.contact(), style.approach()
    turn = style.turn()

    def grasp(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        _, door_rot = ctx.kin.body_pose(door)
        z = turn @ _tilted(door_rot[:, 1], pitch)
        rot = _frame(z, _UP)
        return ctx.kin.site_pos(handle) + np.array([0.0, 0.0, height]) + 0.005 * z + _along_fingers(contact, rot), rot

    def pre(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        pos, rot = grasp(ctx)
        return pos - 0.11 * rot[:, 2] + _along_fingers(far, rot), rot

    goal = style.goal(-0.78, 0.08)
    return [
        _JointMove("approach", pre, _OPEN, then=_carried(grasp, door, joint, goal, yaw_per_rad=0.7)),
        _CartesianMove("reach", _toward(grasp), _OPEN, speed=0.03),
        _Gripper("grasp", _CLOSED, 4),
        _Drive("open", joint, door, goal, _CLOSED, rate=0.07, reached=lambda v: v < goal + 0.1, yaw_per_rad=0.7),
        _Gripper("release", _OPEN, 3),
        _CartesianMove("retreat", _retreat(0.10), _OPEN, speed=0.035, tol=0.03),
    ]


def _kettle(ids: _Ids, style: _Style) -> list[_Phase]:
    # The handle is a horizontal bar along the kettle's x axis, 0.259 m above its base. The hand comes from the
    # robot's side, pitched slightly down, and pinches the bar from above and below (a top grasp would put the
    # wrist into the oven's knobs at the goal burner; hooking the bar from below folds the forearm into the
    # robot's pedestal). The 6.4 cm bar leaves about 8 mm on each side of the open fingers, so this approach
    # is slower, settles before the reach, and jitters its direction less. The hand lifts, carries the kettle over
    # the top-left burner, sets it down, opens, centres the open fingers on the bar and backs out horizontally.
    kettle, handle = ids.body("kettleroot"), ids.site("kettle_site")
    _, goals, _ = _kitchen_constants()
    goal = goals["kettle"][:3] + np.array([*(0.015 * style.noise.goal_spread * style.rng.uniform(-1, 1, 2)), 0.0])
    z = _tilted(np.array([0.0, 1.0, 0.0]), 15.0 + style.angle())
    hand = _frame(z, np.array([1.0, 0.0, 0.0]))
    contact, far = _along_fingers(style.contact(), hand), _along_fingers(style.approach(), hand)
    lift = 0.06 + 0.01 * style.noise.goal_spread * style.rng.uniform(-1, 1)

    def grasp(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        return ctx.kin.site_pos(handle) - 0.017 * z + contact, hand

    def pre(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        return grasp(ctx)[0] - 0.09 * z + far, hand

    def carry(ctx: _Context) -> np.ndarray:
        here = ctx.kin.body_pose(kettle)[0]
        return np.array([goal[0] - here[0], goal[1] - here[1], 0.0])

    def lower(ctx: _Context) -> np.ndarray:
        return np.array([0.0, 0.0, goal[2] + 0.005 - ctx.kin.body_pose(kettle)[0][2]])

    def centre(ctx: _Context) -> np.ndarray:
        return np.array([0.0, 0.0, ctx.kin.site_pos(handle)[2] - ctx.pose_cmd()[0][2]])

    return [
        _JointMove("approach", pre, _OPEN, tol=0.006, settle=0.015),
        _CartesianMove("reach", _toward(grasp), _OPEN, speed=0.015, tol=0.005),
        _Gripper("grasp", _CLOSED, 4),
        _CartesianMove("lift", _offset(lambda ctx: lift * _UP), _CLOSED, speed=0.025),
        _CartesianMove("carry", _offset(carry), _CLOSED, speed=0.03, tol=0.02),
        _CartesianMove("place", _offset(lower), _CLOSED, speed=0.02),
        _Gripper("release", _OPEN, 3),
        _CartesianMove("centre", _offset(centre), _OPEN, speed=0.01, tol=0.006, patience=3),
        _CartesianMove("retreat", _offset(lambda ctx: np.array([0.0, -0.07, 0.0])), _OPEN, speed=0.035, tol=0.03),
    ]


def _light_switch(ids: _Ids, style: _Style) -> list[_Phase]:
    # A lever under the hood, hinged about the vertical; the closed fingers push its tip from the +x side.
    lever, tip, joint = ids.body("lightswitchroot"), ids.site("light_site"), ids.joint("light_switch")
    hand = style.turn() @ _facing(np.array([0.0, 1.0, 0.0]))
    contact, far = style.contact(), style.approach()

    def touch(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        return ctx.kin.site_pos(tip) + np.array([0.045, -0.02, 0.0]) + contact, hand

    def pre(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        return touch(ctx)[0] + np.array([0.02, -0.10, 0.0]) + far, hand

    return [
        _JointMove("approach", pre, _CLOSED),
        _CartesianMove("reach", _toward(touch), _CLOSED, speed=0.03, tol=0.008),
        _Drive("push", joint, lever, -0.72, _CLOSED, rate=0.1, reached=lambda v: v < -0.6, turn_hand=False),
        _CartesianMove("retreat", _offset(lambda ctx: np.array([0.02, -0.07, 0.0])), _CLOSED, speed=0.035, tol=0.04),
    ]


def _slide_cabinet(ids: _Ids, style: _Style) -> list[_Phase]:
    # The slide door's handle is a vertical bar; the closed fingers push it from its -x side.
    door, handle, joint = ids.body("slidelink"), ids.site("slide_site"), ids.joint("slide_cabinet")
    hand = style.turn() @ _facing(np.array([0.0, 1.0, 0.0]))
    contact, far = style.contact(), style.approach()
    goal = style.goal(0.33, 0.05)

    def touch(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        return ctx.kin.site_pos(handle) + np.array([-0.045, -0.01, 0.0]) + contact, hand

    def pre(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
        return touch(ctx)[0] + np.array([-0.02, -0.10, 0.0]) + far, hand

    return [
        _JointMove("approach", pre, _CLOSED),
        _CartesianMove("reach", _toward(touch), _CLOSED, speed=0.03, tol=0.008),
        _Drive("push", joint, door, goal + 0.03, _CLOSED, rate=0.035, reached=lambda v: v > goal - 0.05,
               turn_hand=False),
        _CartesianMove("retreat", _offset(lambda ctx: np.array([-0.02, -0.07, 0.0])), _CLOSED, speed=0.035, tol=0.03),
    ]


def _knob(knob_body: str, knob_site: str, knob_joint: str) -> Callable[[_Ids, _Style], list[_Phase]]:
    # An oven knob: a vertical bar on a dial whose axis points at the robot. The hand comes straight at it, pinches
    # the bar across and turns with the dial.
    def build(ids: _Ids, style: _Style) -> list[_Phase]:
        knob, site, joint = ids.body(knob_body), ids.site(knob_site), ids.joint(knob_joint)
        hand = style.turn() @ _facing(np.array([0.0, 1.0, 0.0]))
        contact, far = _along_fingers(style.contact(), hand), _along_fingers(style.approach(), hand)
        goal = style.goal(-1.0, 0.1)

        def grasp(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
            return ctx.kin.site_pos(site) + np.array([0.0, -0.01, 0.0]) + contact, hand

        def pre(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
            return grasp(ctx)[0] + np.array([0.0, -0.08, 0.0]) + far, hand

        return [
            _JointMove("approach", pre, _OPEN, then=_carried(grasp, knob, joint, goal)),
            _CartesianMove("reach", _toward(grasp), _OPEN, speed=0.02, tol=0.008),
            _Gripper("grasp", _CLOSED, 4),
            _Drive("turn", joint, knob, goal, _CLOSED, rate=0.06, reached=lambda v: v < goal + 0.15),
            _Gripper("release", _OPEN, 3),
            _CartesianMove("retreat", _retreat(0.08), _OPEN, speed=0.03, tol=0.03),
        ]
    return build


_SUBTASKS: dict[str, Callable[[_Ids, _Style], list[_Phase]]] = {
    "microwave": _microwave,
    "kettle": _kettle,
    "light switch": _light_switch,
    "slide cabinet": _slide_cabinet,
    "bottom burner": _knob("knob 2", "knob2_site", "knob_Joint_2"),
    "top burner": _knob("knob 4", "knob4_site", "knob_Joint_4"),
}


# --------------------------------------------------------------------------------------------------- controller


class ScriptedKitchenController:
    """Performs a list of kitchen tasks in order from the env's observations (see the module docstring).

    Args:
        env: a FrankaKitchen-v1 env (read for its model, time step and action mapping; never stepped here).
        noise: the demonstrator's variation; :meth:`HumanNoise.none` for the nominal controller.
        max_attempts: tries per subtask before the controller gives up on it and goes on with the next.
    """

    def __init__(self, env: Any, noise: HumanNoise | None = None, max_attempts: int = 2) -> None:
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
        unwrapped = env.unwrapped
        robot = unwrapped.robot_env
        self.model: mujoco.MjModel = unwrapped.model
        self.dt = float(robot.dt)
        self.act_mid = np.asarray(robot.act_mid, dtype=np.float64)[:_ROBOT]
        self.act_rng = np.asarray(robot.act_rng, dtype=np.float64)[:_ROBOT]
        self.kin = KitchenKinematics(self.model, robot.robot_pos_bound)
        self.noise = noise if noise is not None else HumanNoise()
        self.max_attempts = int(max_attempts)
        self._ids = _Ids(self.model)
        # Fastest joint motion the arm keeps up with: moving at v needs the position target about v * (dt/2 + lag)
        # ahead of the observed position while the action reaches act_rng * dt ahead, and the actuator's force
        # limit against the joint damping caps v at forcerange / damping.
        reach = self.act_rng[:_ARM] * self.dt
        servo = reach * self.dt / (0.5 * self.dt + self.kin.servo_lag[:_ARM])
        force = self.model.actuator_forcerange[:_ARM, 1] / self.model.dof_damping[:_ARM] * self.dt
        self._step_limit = np.minimum(servo, force)
        self._integral_gain = 0.3
        self._integral_leak = 0.9
        self._integral_limit = 0.04
        self._integral_band = 0.01
        self._tasks: list[str] = []

    # ---- state --------------------------------------------------------------------------------------

    @property
    def tasks(self) -> list[str]:
        """The tasks of the current episode, in order."""
        return list(self._tasks)

    @property
    def current_task(self) -> str | None:
        """The task being performed (``None`` once all are over)."""
        return self._tasks[self._task] if self._task < len(self._tasks) else None

    @property
    def finished(self) -> bool:
        """Every task was performed or given up."""
        return self._task >= len(self._tasks)

    @property
    def phase(self) -> str:
        """``"<task>: <phase>"`` of the current step, or ``"rest"``."""
        if self.finished:
            return "rest"
        return f"{self.current_task}: {self._phases[self._k].name}"

    @property
    def attempts(self) -> dict[str, int]:
        """Attempts made per task so far."""
        return dict(self._attempts)

    @property
    def given_up(self) -> list[str]:
        """Tasks the controller stopped trying (not completed after ``max_attempts``)."""
        return list(self._given_up)

    @property
    def planning_failures(self) -> list[str]:
        """Phases that could not be planned (no inverse-kinematics solution), each ending its attempt."""
        return list(self._planning_failures)

    # ---- episode ------------------------------------------------------------------------------------

    def _qpos(self, observation: np.ndarray) -> np.ndarray:
        obs = np.asarray(observation, dtype=np.float64)
        if obs.shape != (self.model.nq + self.model.nv,):
            raise ValueError(
                f"expected the env's observation vector of {self.model.nq + self.model.nv} numbers (the 'observation' "
                f"entry of the dict observation), got shape {obs.shape}"
            )
        return np.concatenate([obs[:_ROBOT], obs[2 * _ROBOT: 2 * _ROBOT + self.model.nq - _ROBOT]])

    def reset(self, observation: np.ndarray, tasks: Sequence[str], rng: np.random.Generator) -> None:
        """Start an episode: ``observation`` is the reset's ``observation`` vector, ``tasks`` the plan, ``rng`` the
        episode's generator (waypoint offsets, timing, action noise)."""
        self._tasks = _check_tasks(tasks, "controller plan")
        qpos = self._qpos(observation)
        self.kin.set_scene(qpos)
        q = qpos[:_ARM].copy()
        self._style = _Style(self.noise, rng)
        self._ctx = _Context(self.kin, q.copy(), q.copy(), self._step_limit, self._style.speed)
        self._q_prev = q.copy()
        self._integral = np.zeros(_ARM)
        self._action_noise = np.zeros(_ROBOT)
        self._gripper = float(np.mean(qpos[_ARM:_ROBOT]))
        self._attempts = {t: 0 for t in self._tasks}
        self._given_up: list[str] = []
        self._planning_failures: list[str] = []
        self._task = -1
        self._next_task(advance=True)

    def _build(self, task: str) -> list[_Phase]:
        phases: list[_Phase] = []
        for phase in _SUBTASKS[task](self._ids, self._style):
            pause = self._style.pause()
            if pause:
                phases.append(_Hold("hesitate", None, pause))
            phases.append(phase)
        return phases

    def _start(self, k: int) -> bool:
        """Begin phase ``k`` of the current attempt; False when it cannot be planned from this state."""
        self._k, self._t = k, 0
        self._ctx.speed = self._style.speed * self._style.phase_speed()
        try:
            self._phases[k].start(self._ctx)
        except KitchenControllerError as exc:
            self._planning_failures.append(f"{self.current_task}: {exc}")
            return False
        return True

    def _next_task(self, advance: bool) -> None:
        """Go to the next task (``advance``) or try the current one again; a rest phase after the last."""
        while True:
            if advance:
                self._task += 1
            if self.finished:
                self._phases = [_Hold("rest", None, None)]
                self._start(0)
                return
            task = self._tasks[self._task]
            self._attempts[task] += 1
            self._phases = self._build(task)
            if self._start(0):
                return
            advance = self._end_attempt(task)

    def _end_attempt(self, task: str) -> bool:
        """After an attempt: True to go on to the next task (done, or out of attempts), False to try again."""
        if task_completed(task, self.kin.qpos):
            return True
        if self._attempts[task] < self.max_attempts:
            return False
        self._given_up.append(task)
        return True

    def _advance(self) -> None:
        while self._t > 0 and self._phases[self._k].done(self._ctx, self._t - 1):
            if self._k + 1 < len(self._phases) and self._start(self._k + 1):
                continue
            self._next_task(advance=self._end_attempt(self._tasks[self._task]))

    def act(self, observation: np.ndarray) -> np.ndarray:
        """The action (9, float64 in [-1, 1]) for the env's ``observation`` vector."""
        if not hasattr(self, "_ctx"):
            raise RuntimeError("call reset(observation, tasks, rng) before act()")
        obs = np.asarray(observation, dtype=np.float64)
        qpos = self._qpos(obs)
        self.kin.set_scene(qpos)
        ctx = self._ctx
        ctx.q_obs = qpos[:_ARM].copy()
        self._advance()
        phase = self._phases[self._k]
        q_cmd = phase.command(ctx, self._t)
        self._t += 1
        if not isinstance(phase, _Hold):
            self._gripper = phase.gripper
        ctx.q_cmd = q_cmd
        velocity = (q_cmd - self._q_prev) / self.dt
        self._q_prev = q_cmd.copy()
        # A leaky integral of the tracking error for loads the model does not know (the kettle in the hand); it
        # learns only while the joint's command is nearly still, so the lag of a fast move does not wind it up.
        error = q_cmd - ctx.q_obs
        still = (np.abs(velocity) * self.dt < self._integral_band) & (np.abs(error) < 0.05)
        self._integral = np.clip(self._integral_leak * self._integral + self._integral_gain * error * still,
                                 -self._integral_limit, self._integral_limit)
        bias = self.kin.gravity(q_cmd, qpos[_ARM:_ROBOT])[:_ARM] / self.kin.kp[:_ARM]
        target = q_cmd + self.kin.servo_lag[:_ARM] * velocity + self._integral + bias
        arm = ((target - obs[:_ARM]) / self.dt - self.act_mid[:_ARM]) / self.act_rng[:_ARM]
        # the fingers are driven like a gripper button: full speed open or closed (the env clips their target)
        fingers = np.full(2, 1.0 if self._gripper > 0.5 * (_OPEN + _CLOSED) else -1.0)
        action = np.concatenate([arm, fingers])
        if self.noise.action_std:
            rho = self.noise.action_correlation
            shock = self.noise.action_std * self._style.rng.standard_normal(_ROBOT)
            self._action_noise = rho * self._action_noise + math.sqrt(1 - rho * rho) * shock
            action = action + self._action_noise
        return np.clip(action, -1.0, 1.0)


# --------------------------------------------------------------------------------------------------- rollouts


@dataclass(frozen=True)
class DemonstrationResult:
    """One recorded episode and what happened in it.

    Attributes:
        episode: the transitions (flattened dict observations, executed actions, the env's rewards and flags).
        plan: the tasks the demonstrator set out to do, in order.
        completed: every task (of the seven) whose joints reached the env's completion region, in the order
            they got there (judged on the noise-free state, the env's own test).
        env_completions: the env's ``episode_task_completions`` at the end (target tasks only).
        step_completions: per step, the env's ``step_task_completions`` (what each reward counted).
        given_up: tasks the controller stopped trying.
        planning_failures: phases the controller could not plan.
    """

    episode: Episode
    plan: tuple[str, ...]
    completed: tuple[str, ...]
    env_completions: tuple[str, ...]
    step_completions: tuple[tuple[str, ...], ...]
    given_up: tuple[str, ...]
    planning_failures: tuple[str, ...]

    @property
    def performed_plan(self) -> bool:
        """Every planned task, and nothing else, was completed, in the planned order."""
        return self.completed == self.plan

    @property
    def performed_prefix(self) -> bool:
        """The completed tasks are the plan's first tasks, in order, and at least one (the episode ran out of time
        or was cut by the dataset size before the rest)."""
        return 0 < len(self.completed) <= len(self.plan) and self.completed == self.plan[: len(self.completed)]


def record_demonstration(
    env: Any,
    controller: ScriptedKitchenController,
    adapter: DictFlattenAdapter,
    plan: Sequence[str],
    *,
    reset_seed: int,
    rng: np.random.Generator,
    max_steps: int | None = None,
) -> DemonstrationResult:
    """Run one episode of ``plan`` with the scripted controller and record it.

    The env is reset with ``reset_seed`` (its observation-noise stream); ``rng`` drives the demonstrator's
    variation. The episode ends when the env terminates or truncates, or after ``max_steps`` (then it is
    neither terminal nor truncated: a cut by the dataset size).
    """
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_INDICES

    obs, _ = env.reset(seed=int(reset_seed))
    controller.reset(obs["observation"], plan, rng)
    data = env.unwrapped.data
    observations = [adapter(obs)]
    actions, rewards, step_completions, completed = [], [], [], []
    terminated = truncated = False
    info: dict[str, Any] = {}
    limit = np.inf if max_steps is None else int(max_steps)
    while not (terminated or truncated) and len(actions) < limit:
        action = controller.act(obs["observation"]).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(adapter(obs))
        actions.append(action)
        rewards.append(float(reward))
        step_completions.append(tuple(info.get("step_task_completions", ())))
        for task in OBS_ELEMENT_INDICES:
            if task not in completed and task_completed(task, data.qpos):
                completed.append(task)
    steps = len(actions)
    flags = np.zeros(steps, dtype=bool)
    term, trunc = flags.copy(), flags.copy()
    term[-1], trunc[-1] = bool(terminated), bool(truncated)
    episode = Episode(
        observations=np.asarray(observations, dtype=np.float32),
        actions=np.asarray(actions, dtype=np.float32),
        rewards=np.asarray(rewards, dtype=np.float64),
        terminations=term,
        truncations=trunc,
    )
    return DemonstrationResult(
        episode=episode,
        plan=tuple(plan),
        completed=tuple(completed),
        env_completions=tuple(info.get("episode_task_completions", ())),
        step_completions=tuple(step_completions),
        given_up=tuple(controller.given_up),
        planning_failures=tuple(controller.planning_failures),
    )


def sample_task_plans(
    kind: str,
    count: int,
    rng: np.random.Generator,
    *,
    targets: Sequence[str] = TARGET_TASKS,
    pool: Sequence[str] = SCRIPTED_TASKS,
    tasks_per_episode: int = 4,
    full_sequence_fraction: float = 0.0,
) -> list[tuple[str, ...]]:
    """Task plans for ``count`` episodes of a recipe.

    ``"complete"``: every plan is ``targets`` in order. ``"undirected"``: ``tasks_per_episode`` distinct tasks of
    ``pool`` in random order, never all of ``targets`` (each such sequence equally likely); with
    ``full_sequence_fraction`` > 0 that fraction of the plans (drawn per episode) is ``targets`` in order instead.

    Raises:
        ValueError: an unknown kind, unknown tasks, or a pool too small for the plan length.
    """
    targets = tuple(_check_tasks(targets, "targets"))
    pool = tuple(_check_tasks(pool, "task pool"))
    if kind == "complete":
        return [targets] * int(count)
    if kind != "undirected":
        raise ValueError(f"unknown plan kind {kind!r}; known: 'complete', 'undirected'")
    if not 1 <= tasks_per_episode <= len(pool):
        raise ValueError(f"tasks_per_episode must be in [1, {len(pool)}] (the pool {list(pool)}), "
                         f"got {tasks_per_episode}")
    if not 0.0 <= full_sequence_fraction <= 1.0:
        raise ValueError(f"full_sequence_fraction must be in [0, 1], got {full_sequence_fraction}")
    if set(targets) <= set(pool) and tasks_per_episode == len(pool):
        raise ValueError(f"every {tasks_per_episode}-task plan from {list(pool)} contains all the targets")
    plans = []
    for _ in range(int(count)):
        if full_sequence_fraction and rng.random() < full_sequence_fraction:
            plans.append(targets)
            continue
        while True:
            plan = tuple(str(t) for t in rng.permutation(np.array(pool, dtype=object))[:tasks_per_episode])
            if not set(targets) <= set(plan):
                plans.append(plan)
                break
    return plans


# --------------------------------------------------------------------------------------------------- recipes


@dataclass(frozen=True)
class _RecipeParams:
    """The manifest's ``params`` of a kitchen recipe (see :func:`_params` for the keys)."""

    tasks_to_complete: tuple[str, ...]
    max_episode_steps: int
    noise: HumanNoise
    max_attempts: int
    tasks_per_episode: int
    full_sequence_fraction: float
    task_pool: tuple[str, ...]
    max_discard_fraction: float


_PARAM_KEYS = {
    "tasks_to_complete", "max_episode_steps", "noise", "max_attempts_per_task", "tasks_per_episode",
    "full_sequence_fraction", "task_pool", "max_discard_fraction",
}


def _params(manifest: DatasetManifest, kind: str) -> _RecipeParams:
    params = dict(manifest.params)
    unknown = sorted(set(params) - _PARAM_KEYS)
    if unknown:
        raise ValueError(f"{manifest.dataset_id}: unknown kitchen recipe parameter(s) {unknown}; "
                         f"known: {sorted(_PARAM_KEYS)}")
    if manifest.env_id != ENV_ID:
        raise ValueError(f"{manifest.dataset_id}: the kitchen recipes make {ENV_ID} data, the manifest says "
                         f"{manifest.env_id}")
    targets = tuple(_check_tasks(params.get("tasks_to_complete", TARGET_TASKS), "tasks_to_complete"))
    pool = tuple(_check_tasks(params.get("task_pool", SCRIPTED_TASKS), "task_pool"))
    steps = int(params.get("max_episode_steps", 280))
    if steps < 1:
        raise ValueError(f"{manifest.dataset_id}: max_episode_steps must be >= 1, got {steps}")
    attempts = int(params.get("max_attempts_per_task", 2))
    if attempts < 1:
        raise ValueError(f"{manifest.dataset_id}: max_attempts_per_task must be >= 1, got {attempts}")
    fraction = float(params.get("full_sequence_fraction", 0.0))
    if kind != "partial" and "full_sequence_fraction" in params:
        raise ValueError(f"{manifest.dataset_id}: full_sequence_fraction belongs to the partial recipe only")
    discard = float(params.get("max_discard_fraction", 0.5))
    if not 0.0 <= discard <= 1.0:
        raise ValueError(f"{manifest.dataset_id}: max_discard_fraction must be in [0, 1], got {discard}")
    return _RecipeParams(
        tasks_to_complete=targets,
        max_episode_steps=steps,
        noise=HumanNoise.from_dict(params.get("noise")),
        max_attempts=attempts,
        tasks_per_episode=int(params.get("tasks_per_episode", 4)),
        full_sequence_fraction=fraction,
        task_pool=pool,
        max_discard_fraction=discard,
    )


def _episode_seed(seed: int, episode: int, attempt: int, stream: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), int(episode), int(attempt), int(stream)])


def _generate(manifest: DatasetManifest, kind: str, size: int | None, seed: int, progress: bool) -> EpisodeDataset:
    params = _params(manifest, kind)
    size = int(manifest.target_transitions if size is None else size)  # type: ignore[arg-type]
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    env = make_kitchen_env(params.tasks_to_complete, params.max_episode_steps)
    adapter = DictFlattenAdapter.from_space(env.observation_space)
    controller = ScriptedKitchenController(env, params.noise, max_attempts=params.max_attempts)
    episodes: list[Episode] = []
    records: list[dict[str, Any]] = []
    discarded: dict[str, int] = {}
    attempts_made = 0
    total = 0
    bar = tqdm(total=size, unit="step", desc=f"kitchen {kind}", disable=not progress, dynamic_ncols=True)
    try:
        while total < size:
            index = len(episodes)
            plan_rng = np.random.default_rng(_episode_seed(seed, index, 0, 2))
            if kind == "complete":
                plan = params.tasks_to_complete
            else:
                fraction = params.full_sequence_fraction if kind == "partial" else 0.0
                plan = sample_task_plans("undirected", 1, plan_rng, targets=params.tasks_to_complete,
                                         pool=params.task_pool, tasks_per_episode=params.tasks_per_episode,
                                         full_sequence_fraction=fraction)[0]
            attempt = 0
            while True:
                attempts_made += 1
                reset_seed = int(_episode_seed(seed, index, attempt, 0).generate_state(1)[0])
                rng = np.random.default_rng(_episode_seed(seed, index, attempt, 1))
                result = record_demonstration(env, controller, adapter, plan, reset_seed=reset_seed, rng=rng,
                                              max_steps=size - total)
                cut = not (result.episode.terminal or bool(result.episode.truncations[-1]))
                directed = plan == params.tasks_to_complete
                reason = _rejection(result, directed=directed, cut=cut)
                if reason is None:
                    break
                discarded[reason] = discarded.get(reason, 0) + 1
                attempt += 1
                if sum(discarded.values()) > params.max_discard_fraction * attempts_made + 10:
                    raise RuntimeError(
                        f"{manifest.dataset_id}: {sum(discarded.values())} of {attempts_made} demonstrations were "
                        f"discarded ({discarded}); the scripted controller is failing these tasks"
                    )
            episodes.append(result.episode)
            total += len(result.episode)
            bar.update(len(result.episode))
            records.append({"plan": list(plan), "completed": list(result.completed), "steps": len(result.episode),
                            "return": float(result.episode.rewards.sum()), "attempt": attempt})
    finally:
        bar.close()
        env.close()
    metadata = {
        "recipe": f"kitchen.{kind}",
        "env_kwargs": {"tasks_to_complete": list(params.tasks_to_complete),
                       "max_episode_steps": params.max_episode_steps},
        "observation_adapter": adapter.to_json(),
        "controller": "yoeo_policies.generation.kitchen.ScriptedKitchenController",
        "noise": params.noise.to_dict(),
        "max_attempts_per_task": params.max_attempts,
        "demonstrations_recorded": attempts_made,
        "demonstrations_discarded": discarded,
        **_summary(records, params.tasks_to_complete),
    }
    return EpisodeDataset(episodes, env_id=ENV_ID, dataset_id=manifest.dataset_id, adapter=adapter.to_json(),
                          metadata=metadata)


def _rejection(result: DemonstrationResult, *, directed: bool, cut: bool) -> str | None:
    """Why a demonstration is not kept (``None``: kept). Directed ones (the targets in order) must do their whole
    plan; undirected ones a prefix of it; any may be cut short by the dataset size."""
    if cut:
        return None if not result.completed or result.performed_prefix else "completed tasks off the plan"
    if directed:
        return None if result.performed_plan else "targets not all completed in order"
    if not result.completed:
        return "no task completed"
    return None if result.performed_prefix else "completed tasks off the plan"


def _summary(records: list[dict[str, Any]], targets: Sequence[str]) -> dict[str, Any]:
    """Mixture statistics: how often each completed-task sequence and each task occurs."""
    sequences: dict[str, int] = {}
    tasks: dict[str, int] = {}
    full = 0
    for record in records:
        key = " > ".join(record["completed"]) or "(none)"
        sequences[key] = sequences.get(key, 0) + 1
        for task in record["completed"]:
            tasks[task] = tasks.get(task, 0) + 1
        full += set(targets) <= set(record["completed"])
    steps = np.array([r["steps"] for r in records])
    return {
        "episodes_completing_all_targets": full,
        "task_completions": dict(sorted(tasks.items())),
        "completed_sequences": dict(sorted(sequences.items(), key=lambda kv: -kv[1])),
        "episode_steps": {"mean": float(steps.mean()), "min": int(steps.min()), "max": int(steps.max())},
        "retried_episodes": sum(r["attempt"] > 0 for r in records),
    }


def generate_complete(
    manifest: DatasetManifest, *, size: int | None, seed: int, device: str, progress: bool, work_dir: Path
) -> EpisodeDataset:
    """``complete``: the four targets in order in every episode, terminated when the last is done (D4RL
    kitchen-complete). The controller runs on the CPU; ``device`` and ``work_dir`` are unused."""
    return _generate(manifest, "complete", size, seed, progress)


def generate_partial(
    manifest: DatasetManifest, *, size: int | None, seed: int, device: str, progress: bool, work_dir: Path
) -> EpisodeDataset:
    """``partial``: undirected episodes with a fraction (``full_sequence_fraction``) that performs the four
    targets in order (D4RL kitchen-partial). ``device`` and ``work_dir`` are unused."""
    return _generate(manifest, "partial", size, seed, progress)


def generate_mixed(
    manifest: DatasetManifest, *, size: int | None, seed: int, device: str, progress: bool, work_dir: Path
) -> EpisodeDataset:
    """``mixed``: undirected episodes only, none completing all four targets (D4RL kitchen-mixed). ``device``
    and ``work_dir`` are unused."""
    return _generate(manifest, "mixed", size, seed, progress)
