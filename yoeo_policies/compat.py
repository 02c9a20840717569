"""Compatibility shims for third-party environment packages.

``patch_gymnasium_robotics_kitchen``
    gymnasium-robotics 1.4.2 cannot build ``FrankaKitchen-v1`` with mujoco >= 3.12.
    ``gymnasium_robotics.utils.mujoco_utils.get_joint_qpos`` (and its three siblings)
    assert ``model.jnt_type[i] in (mjJNT_HINGE, mjJNT_SLIDE)``. ``model.jnt_type[i]`` is a
    ``np.int32`` and tuple membership evaluates ``mjtJoint.__eq__(np.int32)``, which the
    newer pybind11 enum bindings answer with ``False``, so the assertion fails during
    ``KitchenEnv.__init__``. The patch swaps in copies of the four functions that cast the
    joint type with ``int()`` first; every returned/written value is unchanged (the
    functions only slice ``qpos``/``qvel``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["kitchen_joint_type_bug_present", "patch_gymnasium_robotics_kitchen"]

def kitchen_joint_type_bug_present() -> bool:
    """Whether the installed mujoco bindings break gymnasium-robotics' joint-type test.

    Returns ``True`` when ``np.int32(mjJNT_HINGE) in (mjJNT_HINGE, mjJNT_SLIDE)`` is ``False``
    (mujoco >= 3.12), which is the exact expression that fails in
    ``gymnasium_robotics.utils.mujoco_utils``.
    """
    import mujoco

    hinge = mujoco.mjtJoint.mjJNT_HINGE
    slide = mujoco.mjtJoint.mjJNT_SLIDE
    return np.int32(int(hinge)) not in (hinge, slide)


def _joint_ndim(model, joint_id: int, free: int, ball: int) -> int:
    import mujoco

    joint_type = int(model.jnt_type[joint_id])
    if joint_type == int(mujoco.mjtJoint.mjJNT_FREE):
        return free
    if joint_type == int(mujoco.mjtJoint.mjJNT_BALL):
        return ball
    assert joint_type in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    return 1


def _joint_id(model, name: str) -> int:
    import mujoco

    joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    assert joint_id != -1, f"Joint with name '{name}' is not part of the model!"
    return joint_id


def _joint_slice(model, name: str, position: bool, ball: int) -> slice:
    """The joint's entries in ``qpos`` (``position``) or ``qvel``; ``ball`` is the size used for a ball joint."""
    joint_id = _joint_id(model, name)
    start = int(model.jnt_qposadr[joint_id] if position else model.jnt_dofadr[joint_id])
    return slice(start, start + _joint_ndim(model, joint_id, free=7 if position else 6, ball=ball))


def _set_joint(target: np.ndarray, where: slice, name: str, value) -> None:
    value = np.array(value)
    if where.stop - where.start > 1:
        assert value.shape == (where.stop - where.start,), f"Value has incorrect shape {name}: {value}"
    target[where] = value


def _set_joint_qpos(model, data, name, value):
    """Set the joint positions (qpos) of the model."""
    _set_joint(data.qpos, _joint_slice(model, name, position=True, ball=4), name, value)


def _set_joint_qvel(model, data, name, value):
    """Set the joints linear and angular (qvel) of the model."""
    _set_joint(data.qvel, _joint_slice(model, name, position=False, ball=3), name, value)


def _get_joint_qpos(model, data, name):
    """Return the joints position and orientation (qpos) of the model."""
    return data.qpos[_joint_slice(model, name, position=True, ball=4)].copy()


def _get_joint_qvel(model, data, name):
    """Return the joints linear and angular velocities (qvel) of the model."""
    # ball=4 reproduces the upstream function exactly (it returns 4 entries for a ball joint).
    return data.qvel[_joint_slice(model, name, position=False, ball=4)].copy()


def patch_gymnasium_robotics_kitchen() -> bool:
    """Make gymnasium-robotics' ``FrankaKitchen-v1`` constructible with mujoco >= 3.12.

    Replaces ``get_joint_qpos``, ``get_joint_qvel``, ``set_joint_qpos`` and ``set_joint_qvel``
    in ``gymnasium_robotics.utils.mujoco_utils`` (looked up there at call time by
    ``robot_get_obs`` and by ``RobotEnv._utils``) with versions that compare ``int`` joint
    types. Call it before ``gym.make("FrankaKitchen-v1")``. Idempotent; does nothing when the
    installed mujoco is not affected. Numerics are unchanged.

    Returns:
        ``True`` if the patch is active after the call (applied now or earlier),
        ``False`` if it was not needed.
    """
    from gymnasium_robotics.utils import mujoco_utils

    if not kitchen_joint_type_bug_present():
        return False
    mujoco_utils.get_joint_qpos = _get_joint_qpos
    mujoco_utils.get_joint_qvel = _get_joint_qvel
    mujoco_utils.set_joint_qpos = _set_joint_qpos
    mujoco_utils.set_joint_qvel = _set_joint_qvel
    return True
