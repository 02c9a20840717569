"""Tests for ``yoeo_policies.compat``."""

from __future__ import annotations

import gymnasium as gym
import gymnasium_robotics
import mujoco
import numpy as np
import pytest

from yoeo_policies import compat

gym.register_envs(gymnasium_robotics)


def test_bug_detection_matches_expression() -> None:
    hinge, slide = mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE
    expected = np.int32(int(hinge)) not in (hinge, slide)
    assert compat.kitchen_joint_type_bug_present() == expected


def test_kitchen_constructs_resets_steps_with_patch() -> None:
    assert compat.patch_gymnasium_robotics_kitchen() == compat.kitchen_joint_type_bug_present()
    # idempotent
    assert compat.patch_gymnasium_robotics_kitchen() == compat.kitchen_joint_type_bug_present()
    env = gym.make("FrankaKitchen-v1")
    try:
        obs, info = env.reset(seed=0)
        assert obs["observation"].shape == (59,)
        assert set(info["tasks_to_complete"]) == set(obs["desired_goal"])
        for _ in range(3):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            assert np.all(np.isfinite(obs["observation"]))
            assert reward == 0.0 and not terminated and not truncated
    finally:
        env.close()


def test_patched_functions_slice_like_upstream() -> None:
    """The replacements return exactly the joint's qpos/qvel slice for every joint type."""
    from gymnasium_robotics.utils import mujoco_utils

    compat.patch_gymnasium_robotics_kitchen()
    model = mujoco.MjModel.from_xml_string(
        """<mujoco><worldbody>
        <body><joint name="h" type="hinge"/><geom size=".1"/>
          <body><joint name="s" type="slide"/><geom size=".1"/>
            <body><joint name="b" type="ball"/><geom size=".1"/></body></body></body>
        <body><freejoint name="f"/><geom size=".1"/></body>
        </worldbody></mujoco>"""
    )
    data = mujoco.MjData(model)
    data.qpos[:] = np.arange(model.nq) + 0.5
    data.qvel[:] = -np.arange(model.nv) - 0.25
    for name, nq, nv in (("h", 1, 1), ("s", 1, 1), ("b", 4, 4), ("f", 7, 6)):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        qa, va = model.jnt_qposadr[jid], model.jnt_dofadr[jid]
        np.testing.assert_array_equal(
            mujoco_utils.get_joint_qpos(model, data, name), data.qpos[qa : qa + nq]
        )
        # upstream get_joint_qvel returns 4 entries for a ball joint; kept as is
        np.testing.assert_array_equal(
            mujoco_utils.get_joint_qvel(model, data, name), data.qvel[va : va + nv]
        )
    mujoco_utils.set_joint_qpos(model, data, "f", np.ones(7))
    mujoco_utils.set_joint_qvel(model, data, "s", 3.0)
    jf = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "f")
    js = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "s")
    np.testing.assert_array_equal(data.qpos[model.jnt_qposadr[jf] :][:7], np.ones(7))
    assert data.qvel[model.jnt_dofadr[js]] == 3.0


@pytest.mark.skipif(
    not compat.kitchen_joint_type_bug_present(), reason="installed mujoco is not affected"
)
def test_upstream_failure_is_the_one_patched() -> None:
    import importlib

    from gymnasium_robotics.utils import mujoco_utils

    fresh = importlib.reload(mujoco_utils)  # reload restores the upstream functions
    try:
        model = mujoco.MjModel.from_xml_string(
            '<mujoco><worldbody><body><joint name="h"/><geom size=".1"/></body></worldbody></mujoco>'
        )
        with pytest.raises(AssertionError):
            fresh.get_joint_qpos(model, mujoco.MjData(model), "h")
    finally:
        compat.patch_gymnasium_robotics_kitchen()
        assert fresh.get_joint_qpos is compat._get_joint_qpos
