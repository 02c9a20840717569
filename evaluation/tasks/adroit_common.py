"""Shared pieces of the four Adroit hand tasks (gymnasium-robotics 1.4.2, ``adroit_*.py``).

Every Adroit env loads an XML from ``gymnasium_robotics/envs/assets/adroit_hand``, edits the
actuators in ``__init__`` (wrist servos kp 10, finger servos kp 1), maps actions with
``ctrl = act_mean + clip(a, -1, 1) * act_rng``, steps ``frame_skip = 5`` substeps of 2 ms, never
terminates and is truncated at 200 steps. ``reset_model`` overwrites a few model rows
(``body_pos``/``body_quat``/``site_pos``) with the env generator and then sets
``qpos = qpos0``, ``qvel = 0``; the edits persist in the model until the next reset.

MuJoCo Warp specifics:

* ``adroit_assets.xml`` declares the contact pair ``C_rfdistal``/``C_lfdistal`` twice. MuJoCo C
  evaluates both entries (two identical condim-1 contacts: twice the stiffness), MuJoCo Warp keys
  explicit pairs by geom pair and keeps one. :func:`build_warp_model` gives every repeated pair its
  own non-colliding copy of ``geom1`` so that MuJoCo Warp emits both contacts too.
* MuJoCo C collides box-box with its primitive ``mjc_BoxBox``; MuJoCo Warp only does so with
  ``mjDSBL_NATIVECCD`` set (else GJK/EPA multi-contact), so the Warp model sets that flag.
* MuJoCo Warp poses world-welded geoms once in ``make_data``; :meth:`AdroitTask.initial_state`
  re-poses them after the per-world ``body_pos``/``body_quat`` edits (Door frame, Pen target, Hammer board).
* Remaining difference: MuJoCo Warp's cylinder multi-contact (cylinder-box/-capsule) differs from C's
  at contact onset (contact count and normals), which limits Pen/Hammer/Door parity to pre-contact horizons.
* Observations and rewards read ``site_xpos``/``xpos``/``xquat``/``sensordata`` right after the last
  substep, without another forward pass: the Gymnasium env reads them stale as well.
"""

from __future__ import annotations

import copy
import os
from typing import Any, ClassVar, Mapping

import mujoco
import numpy as np
import torch

from evaluation.tasks.base import ResetSample, Sim, Task, TaskState, Transition, WarpSizes


__all__ = [
    "ADROIT_ASSET_DIR",
    "AdroitTask",
    "adroit_xml_path",
    "bonus",
    "build_warp_model",
    "np_dot3",
    "np_norm3",
    "quat2euler",
    "refresh_static_geoms",
    "static_geom_ids",
]

def _gymnasium_robotics_dir() -> str:
    import gymnasium_robotics

    return os.path.dirname(os.path.realpath(gymnasium_robotics.__file__))

ADROIT_ASSET_DIR = os.path.join(_gymnasium_robotics_dir(), "envs", "assets", "adroit_hand")

def adroit_xml_path(xml_file: str) -> str:
    """Absolute path of an Adroit XML shipped with gymnasium-robotics (e.g. ``adroit_door.xml``)."""
    return os.path.join(ADROIT_ASSET_DIR, xml_file)

def _name2id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    idx = mujoco.mj_name2id(model, obj, name)
    if idx < 0:
        raise KeyError(f"{obj.name} '{name}' not in model")
    return int(idx)

_GEOM_COPY_ATTRS = (
    "type", "size", "pos", "quat", "fromto", "friction", "margin", "gap", "solref", "solimp",
    "solmix", "priority", "condim", "group", "meshname", "fitscale", "typeinertia",
)  # fmt: skip
"""Geom attributes a ghost copies; one that this MuJoCo's ``MjsGeom`` lacks is skipped (``solmix`` is gone in
mujoco 4.2), and the model checks below still require the ghost model to match the env model."""

_MUST_MATCH = (
    "body_mass", "body_inertia", "body_ipos", "body_iquat", "body_pos", "body_quat", "site_pos",
    "qpos0", "jnt_dofadr", "dof_damping", "dof_armature", "dof_frictionloss", "actuator_ctrlrange",
    "actuator_gear", "sensor_adr", "pair_dim", "pair_friction", "pair_solref",
    "pair_solreffriction", "pair_solimp", "pair_margin", "pair_gap",
)  # fmt: skip

def build_warp_model(xml_file: str, env_model: mujoco.MjModel) -> mujoco.MjModel:
    """The model for MuJoCo Warp: ``env_model`` plus one ghost geom per repeated contact pair.

    Each repeated ``<pair>`` gets a copy of its ``geom1`` on the same body with
    ``contype = conaffinity = 0`` (it collides only through that pair) and zero mass (every Adroit
    body has an explicit inertial, so inertia is unchanged; asserted). The env's actuator edits are
    copied from ``env_model``. Asserted: bodies, sites, dofs, actuators, sensors, pair parameters
    and the copied geoms equal the env model, so observation/reward indices carry over.
    """
    spec = mujoco.MjSpec.from_file(adroit_xml_path(xml_file))
    seen: dict[tuple[str, str], int] = {}
    for pair in spec.pairs:
        key = (pair.geomname1, pair.geomname2)
        count = seen.get(key, 0)
        seen[key] = count + 1
        if count == 0:
            continue
        src = spec.geom(pair.geomname1)
        ghost = src.parent.add_geom()
        for attr in _GEOM_COPY_ATTRS:
            if hasattr(src, attr):
                setattr(ghost, attr, copy.copy(getattr(src, attr)))
        ghost.name = f"{src.name}__pair_copy{count}"
        ghost.contype = 0
        ghost.conaffinity = 0
        ghost.density = 0.0
        ghost.mass = 0.0
        pair.geomname1 = ghost.name
    model = spec.compile()
    # MuJoCo C collides box-box with its primitive mjc_BoxBox (up to 8 contacts); MuJoCo Warp
    # uses that collider only when NATIVECCD is disabled (otherwise GJK/EPA multi-contact, which
    # found 1 contact where C had 3 for the palm against the door). MuJoCo Warp reads this flag
    # for nothing else.
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)
    model.actuator_gainprm[:] = env_model.actuator_gainprm
    model.actuator_biasprm[:] = env_model.actuator_biasprm

    for name in _MUST_MATCH:
        if not np.array_equal(getattr(env_model, name), getattr(model, name)):
            raise AssertionError(f"ghost-geom model differs from the env model in {name}")
    for k in range(model.npair):
        g_env, g_new = int(env_model.pair_geom1[k]), int(model.pair_geom1[k])
        for name in ("geom_type", "geom_size", "geom_pos", "geom_quat", "geom_friction",
                     "geom_margin", "geom_gap", "geom_bodyid", "geom_condim"):  # fmt: skip
            if not np.array_equal(getattr(env_model, name)[g_env], getattr(model, name)[g_new]):
                raise AssertionError(f"geom1 of contact pair {k} differs in {name}")
    return model

class AdroitTask(Task):
    """Base of the Adroit tasks: action map, Warp model, reset, sparse/dense reward selection.

    Subclasses define the ids (:meth:`_init_ids`), the random part of ``reset_model``
    (:meth:`sample_model_edits`), :meth:`observation`, :meth:`dense_reward` and :meth:`success`,
    each written after the env method of the same meaning.

    Args:
        reward_type: ``"dense"`` (``AdroitHand<X>-v1``) or ``"sparse"`` (``AdroitHand<X>Sparse-v1``).
    """

    dense_env_id: ClassVar[str]
    sparse_env_id: ClassVar[str]
    xml_file: ClassVar[str]
    max_episode_steps = 200
    warp_sizes = WarpSizes(nconmax=96, njmax=512)

    def __init__(self, reward_type: str = "dense") -> None:
        kind = reward_type.lower()
        if kind not in ("dense", "sparse"):
            raise ValueError(f"Unknown reward type, expected `dense` or `sparse` but got {reward_type}")
        self.sparse_reward = kind == "sparse"
        self.env_id = self.sparse_env_id if self.sparse_reward else self.dense_env_id
        self._ids_ready = False

    # ---- construction ---------------------------------------------------------------------------

    def _ensure_ids(self) -> None:
        if not self._ids_ready:
            env = self.reference_env.unwrapped
            self._init_ids(env.model)
            self.act_mean = torch.from_numpy(np.asarray(env.act_mean, dtype=np.float64).copy())
            self.act_rng = torch.from_numpy(np.asarray(env.act_rng, dtype=np.float64).copy())
            self._ids_ready = True

    def _id(self, obj: mujoco.mjtObj, name: str) -> int:
        return _name2id(self.mj_model, obj, name)

    def _init_ids(self, model: mujoco.MjModel) -> None:
        raise NotImplementedError

    def warp_mj_model(self) -> mujoco.MjModel:
        """The env model with the duplicated contact pair made explicit (see :func:`build_warp_model`)."""
        return build_warp_model(self.xml_file, self.mj_model)

    def info_success(self, info: Mapping[str, Any]) -> bool:
        return bool(info["success"])

    # ---- reset --------------------------------------------------------------------------------

    def sample_model_edits(self, rng: np.random.Generator) -> dict[str, dict[int, np.ndarray]]:
        """Draw the ``reset_model`` model edits in the env's order: ``{field: {row: value}}``."""
        raise NotImplementedError

    def episode_constants(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Constants ``reset_model`` measures after ``set_state`` (default: none)."""
        return {}

    def reset_model(self, rng: np.random.Generator) -> ResetSample:
        self._ensure_ids()
        env = self.reference_env.unwrapped
        edits = self.sample_model_edits(rng)
        fields = {}
        for name in self.batched_model_fields:
            value = np.array(getattr(env.model, name), dtype=np.float64)
            for row, row_value in edits.get(name, {}).items():
                value[row] = row_value
            fields[name] = value
        qpos, qvel = env.init_qpos.copy(), env.init_qvel.copy()
        extras: dict[str, np.ndarray] = {}
        if type(self).episode_constants is not AdroitTask.episode_constants:
            model = self._scratch_model()
            for name, value in fields.items():
                getattr(model, name)[:] = value
            data = mujoco.MjData(model)
            data.qpos[:], data.qvel[:] = qpos, qvel
            mujoco.mj_forward(model, data)
            extras = self.episode_constants(model, data)
        return ResetSample(qpos=qpos, qvel=qvel, model_fields=fields, extras=extras)

    def _scratch_model(self) -> mujoco.MjModel:
        if not hasattr(self, "_scratch"):
            self._scratch = copy.copy(self.mj_model)
        return self._scratch

    # ---- batched functions --------------------------------------------------------------------

    def initial_state(self, sim: Sim, extras: Mapping[str, torch.Tensor]) -> TaskState:
        """The reset's extras; on MuJoCo Warp also re-poses the static geoms (see below).

        MuJoCo Warp computes the pose of world-welded ("static") geoms once, in ``make_data``, and
        its ``forward`` skips them, so a per-world ``body_pos``/``body_quat`` edit of a static body
        (Door's frame posts, Pen's target, Hammer's board) would leave its collision geoms where
        the XML put them. They are recomputed here from the fresh body poses.
        """
        if sim.qpos.dtype == torch.float32:
            refresh_static_geoms(sim)
        return dict(extras)

    def action_to_ctrl(
        self, action: torch.Tensor, sim: Sim, state: TaskState, t: torch.Tensor
    ) -> torch.Tensor:
        """``ctrl = act_mean + clip(a, -1, 1) * act_rng`` in float64 (NumPy's promotion)."""
        self._ensure_ids()
        a = torch.clamp(action, -1.0, 1.0).to(torch.float64)
        return self.device_constant(self.act_mean, a.device) + a * self.device_constant(self.act_rng, a.device)

    def dense_reward(self, sim: Sim, state: TaskState) -> torch.Tensor:
        """Batched dense reward of ``step``, shape ``(nworld,)``."""
        raise NotImplementedError

    def success(self, sim: Sim, state: TaskState) -> torch.Tensor:
        """Batched ``info["success"]`` (``goal_achieved``), shape ``(nworld,)`` bool."""
        raise NotImplementedError

    def transition(
        self,
        sim: Sim,
        action: torch.Tensor,
        before: Mapping[str, torch.Tensor],
        state: TaskState,
        t: torch.Tensor,
    ) -> Transition:
        self._ensure_ids()
        success = self.success(sim, state)
        if self.sparse_reward:
            hit = torch.full(success.shape, 10.0, dtype=sim.qpos.dtype, device=success.device)
            reward = torch.where(success, hit, torch.full_like(hit, -0.1))
        else:
            reward = self.dense_reward(sim, state)
        return Transition(reward=reward, terminated=self.no_success(reward), success=success, state=state)

def _mul_quat(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )

def _quat_to_mat(q: torch.Tensor) -> torch.Tensor:
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)

def static_geom_ids(mjm: mujoco.MjModel) -> np.ndarray:
    """Geoms MuJoCo Warp treats as static: on a world-welded, non-mocap body other than the world."""
    body = mjm.geom_bodyid
    static = (mjm.body_weldid[body] == 0) & (mjm.body_mocapid[mjm.body_rootid[body]] == -1) & (body > 0)
    return np.flatnonzero(static)

def refresh_static_geoms(sim: Sim) -> None:
    """Recompute ``geom_xpos`` and ``geom_xmat``/``geom_xquat`` of the static geoms of every world from
    ``xpos``/``xquat``.

    Uses the body poses of the last ``forward`` (per-world model edits included), in float64,
    as ``mj_kinematics`` does: ``geom_xpos = xpos + R(xquat) geom_pos``,
    ``geom_xmat = R(xquat * geom_quat)``.
    """
    ids = static_geom_ids(sim.mjm)
    if ids.size == 0:
        return
    index = torch.as_tensor(ids, device=sim.qpos.device)
    bodies = torch.as_tensor(sim.mjm.geom_bodyid[ids], device=sim.qpos.device)
    xpos = sim.xpos[:, bodies].double()
    xquat = sim.xquat[:, bodies].double()
    geom_pos = sim.model("geom_pos")[:, index].double()
    geom_quat = sim.model("geom_quat")[:, index].double()
    rot = _quat_to_mat(xquat)
    geom_xpos = xpos + (rot @ geom_pos.expand_as(xpos).unsqueeze(-1)).squeeze(-1)
    geom_xquat = _mul_quat(xquat, geom_quat.expand_as(xquat))
    sim.data("geom_xpos")[:, index] = geom_xpos.to(sim.data("geom_xpos").dtype)
    # MuJoCo Warp 4.0 keeps geom_xmat, 4.2 geom_xquat instead; MuJoCo C 4.2 keeps both: write what exists
    written = 0
    for name in ("geom_xmat", "geom_xquat"):
        try:
            target = sim.data(name)
        except AttributeError:
            continue
        value = _quat_to_mat(geom_xquat) if name == "geom_xmat" else geom_xquat
        target[:, index] = value.to(target.dtype)
        written += 1
    if not written:
        raise AttributeError("the simulator's data has neither geom_xmat nor geom_xquat")

def bonus(condition: torch.Tensor, value: float, like: torch.Tensor) -> torch.Tensor:
    """``value`` where ``condition`` else ``0`` (adding 0.0 leaves a float64 sum bit-unchanged)."""
    zero = torch.zeros_like(like)
    return torch.where(condition, zero + value, zero)

def np_norm3(x: torch.Tensor) -> torch.Tensor:
    """Norm over the last dim, ``np.linalg.norm`` of 3-vectors to an ulp or two.

    NumPy takes ``sqrt(x.dot(x))`` through OpenBLAS's ``ddot``, whose summation order (fused or not) depends on
    the CPU's kernel, so neither this nor any fixed order is bit-equal to NumPy on every x86 CPU.
    """
    return torch.linalg.vector_norm(x, dim=-1)

def np_dot3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``np.dot`` of 3-vectors, ``fma(a2, b2, fma(a1, b1, a0*b0))``, to an ulp or two.

    That is OpenBLAS's ``ddot`` order where its kernel fuses (seen on AVX-512 CPUs); other kernels sum the
    unfused products (seen on an AVX2-only CPU), so NumPy's last bit depends on the CPU.
    """
    s = a[..., 0] * b[..., 0]
    s = torch.addcmul(s, a[..., 1], b[..., 1])
    return torch.addcmul(s, a[..., 2], b[..., 2])

def quat2euler(quat: torch.Tensor) -> torch.Tensor:
    """``gymnasium_robotics.utils.rotations.quat2euler`` (``mat2euler(quat2mat(q))``), batched.

    Same operations in the same order; ``atan2`` may differ from NumPy's by an ulp.
    """
    eps = float(np.finfo(np.float64).eps)
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    nq = ((w * w + x * x) + y * y) + z * z
    s = 2.0 / nq
    X, Y, Z = x * s, y * s, z * s
    wX, wY, wZ = w * X, w * Y, w * Z
    xX, xY, xZ = x * X, x * Y, x * Z
    yY, yZ, zZ = y * Y, y * Z, z * Z
    valid = nq > eps
    one, zero = torch.ones_like(w), torch.zeros_like(w)
    m00 = torch.where(valid, 1.0 - (yY + zZ), one)
    m01 = torch.where(valid, xY - wZ, zero)
    m02 = torch.where(valid, xZ + wY, zero)
    m10 = torch.where(valid, xY + wZ, zero)
    m11 = torch.where(valid, 1.0 - (xX + zZ), one)
    m12 = torch.where(valid, yZ - wX, zero)
    m22 = torch.where(valid, 1.0 - (xX + yY), one)
    cy = torch.sqrt(m22 * m22 + m12 * m12)
    cond = cy > eps * 4.0
    e2 = torch.where(cond, -torch.atan2(m01, m00), -torch.atan2(-m10, m11))
    e1 = -torch.atan2(-m02, cy)
    e0 = torch.where(cond, -torch.atan2(m12, m22), zero)
    return torch.stack([e0, e1, e2], dim=-1)
