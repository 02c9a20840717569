"""The task interface: one Gymnasium task as plain batched functions of the simulator state.

A task module (one per task, e.g. :mod:`evaluation.tasks.hopper`) subclasses :class:`Task` and
reads like its Gymnasium environment: ``reset_model`` draws the reset distribution on the host with
the episode's own ``np.random.Generator`` (so resets are bit-for-bit Gymnasium's), and
``observation``/``transition``/``action_to_ctrl`` are batched torch functions of a :class:`Sim`
(the simulator arrays of all worlds, one row per world).

The same functions run on two kinds of :class:`Sim`:

* ``Sim.from_warp``: zero-copy float32 views of MuJoCo Warp arrays, shape ``(nworld, ...)``,
  used by the ``warp`` backend;
* ``Sim.from_mujoco``: float64 views of one MuJoCo C ``MjData`` (``nworld = 1``), used by tests to
  check the formulas against the Gymnasium environment exactly.

Call order the backends follow for one episode (``t`` = env steps completed so far, per world)::

    mj_resetData semantics (qpos0, qvel 0, ctrl 0, warmstart 0)
    sample = task.reset_model(rng)                          # host, float64, consumes rng like env.reset
    upload sample.model_fields, then sample.qpos/qvel; forward
    state = task.initial_state(sim, extras)                 # extras: sample.extras stacked per world
    obs_0 = task.observation(sim, state, t=0)
    loop:
        ctrl = task.action_to_ctrl(action, sim, state, t)   # t steps done, before the physics
        before = task.before_step(sim, state)
        frame_skip x mj_step (ctrl held constant)
        t += 1
        tr = task.transition(sim, action, before, state, t) # reward/terminated/success, new state
        obs_t = task.observation(sim, tr.state, t)
        truncated = t >= max_episode_steps

Kinematic arrays (``xpos``, ``xquat``, ``site_xpos``, ``sensordata``) read in ``transition`` and
``observation`` after a step come from the last substep's forward pass, exactly as Gymnasium reads them
after ``mj_step``; backends never call ``forward`` between the physics and these functions.

Stateful tasks (FrankaKitchen's remaining-task mask, its pre-drawn observation-noise stream) keep their
state in the ``state`` dict of per-world tensors: created by :meth:`Task.initial_state` from the host
``extras`` of :class:`ResetSample`, returned updated by :meth:`Task.transition`. Backends freeze the state
of finished worlds; a task never needs to know which worlds are still running.

Per-world model edits at reset (Adroit's ``body_pos``/``body_quat``/``site_pos``) are declared in
:attr:`Task.batched_model_fields` and returned as whole per-world field values in
:attr:`ResetSample.model_fields`; the backend uploads them before ``qpos``/``qvel`` and ``forward``,
and derives nothing from them (Gymnasium calls no ``mj_setConst`` either).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, ClassVar, Mapping, Sequence

import gymnasium as gym
import mujoco
import numpy as np
import torch

TaskState = dict[str, torch.Tensor]
"""Per-world task state: every tensor has the world batch as its leading dimension."""


@dataclass(frozen=True)
class WarpSizes:
    """Capacity of the MuJoCo Warp contact and constraint buffers for one task.

    Attributes:
        nconmax: contacts per world (the pool ``nconmax * nworld`` is shared by all worlds);
            ``None`` uses MuJoCo Warp's heuristic.
        njmax: constraint rows per world (strict per-world limit); ``None`` uses the heuristic.
    """

    nconmax: int | None = None
    njmax: int | None = None


@dataclass
class ResetSample:
    """One episode's reset, drawn on the host in float64 exactly as the Gymnasium env draws it.

    Attributes:
        qpos: ``(nq,)`` float64 joint positions passed to ``set_state``.
        qvel: ``(nv,)`` float64 joint velocities passed to ``set_state``.
        model_fields: whole per-world values of the fields named in ``Task.batched_model_fields``,
            e.g. ``{"body_pos": (nbody, 3) array}`` with the env's edits applied to the model's values.
        extras: per-episode host arrays the task's device state is built from (for example a
            pre-drawn observation-noise stream); each is stacked over worlds and handed to
            :meth:`Task.initial_state` as a tensor of shape ``(nworld, *array.shape)``.
    """

    qpos: np.ndarray
    qvel: np.ndarray
    model_fields: dict[str, np.ndarray] = field(default_factory=dict)
    extras: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class Transition:
    """What one env step produced for every world (batched tensors, leading dimension ``nworld``).

    Attributes:
        reward: ``(nworld,)`` rewards in the simulator's float dtype.
        terminated: ``(nworld,)`` bool, Gymnasium's ``terminated``.
        success: ``(nworld,)`` bool, the task's per-step success signal (Adroit ``goal_achieved``,
            kitchen "all tasks done"); all False for tasks without one.
        state: the task state after the step (the input state when the task has none).
    """

    reward: torch.Tensor
    terminated: torch.Tensor
    success: torch.Tensor
    state: TaskState = field(default_factory=dict)


class Sim:
    """Simulator arrays of a batch of worlds as torch tensors (one row per world).

    Data fields are reached as attributes (``sim.qpos``, ``sim.site_xpos``, ...) or through
    :meth:`data`; model fields through :meth:`model` (leading dimension ``nworld`` for the batched
    fields, 1 otherwise, so they broadcast). ``mjm`` is the host ``MjModel`` for name lookups.
    Tensors are views: they change when the simulator steps.
    """

    def __init__(
        self,
        mjm: mujoco.MjModel,
        data: Mapping[str, torch.Tensor],
        model: Mapping[str, torch.Tensor],
    ) -> None:
        self.mjm = mjm
        self._data = data
        self._model = model

    @classmethod
    def from_warp(cls, mjm: mujoco.MjModel, m: Any, d: Any) -> "Sim":
        """Zero-copy views of a MuJoCo Warp ``Model``/``Data`` pair (float32, on the Warp device)."""
        import warp as wp

        return cls(mjm, _LazyFields(lambda name: wp.to_torch(getattr(d, name))),
                   _LazyFields(lambda name: wp.to_torch(getattr(m, name))))

    @classmethod
    def from_mujoco(cls, mjm: mujoco.MjModel, mjd: mujoco.MjData) -> "Sim":
        """Float64 views of one MuJoCo C ``MjData`` (``nworld = 1``), for checking formulas exactly."""

        def data(name: str) -> torch.Tensor:
            return torch.from_numpy(np.asarray(getattr(mjd, name))).unsqueeze(0)

        def model(name: str) -> torch.Tensor:
            return torch.from_numpy(np.asarray(getattr(mjm, name))).unsqueeze(0)

        return cls(mjm, _LazyFields(data), _LazyFields(model))

    def data(self, name: str) -> torch.Tensor:
        """Data field ``name`` (for example ``"qpos"``, ``"site_xpos"``), shape ``(nworld, ...)``."""
        return self._data[name]

    def model(self, name: str) -> torch.Tensor:
        """Model field ``name`` (for example ``"body_pos"``), shape ``(nworld or 1, ...)``."""
        return self._model[name]

    def __getattr__(self, name: str) -> torch.Tensor:
        if name.startswith("_"):
            raise AttributeError(name)
        try:
            return self._data[name]
        except (KeyError, AttributeError) as exc:
            raise AttributeError(f"simulator data has no field {name!r}") from exc


class _LazyFields(dict):
    """A dict that builds (and caches) a tensor view the first time a field is asked for."""

    def __init__(self, make: Any) -> None:
        super().__init__()
        self._make = make

    def __missing__(self, name: str) -> torch.Tensor:
        value = self._make(name)
        self[name] = value
        return value


class Task(abc.ABC):
    """A Gymnasium task as plain batched functions of the simulator state.

    Subclasses set the class attributes and implement :meth:`reset_model`, :meth:`observation`
    and :meth:`transition`; override :meth:`action_to_ctrl`, :meth:`before_step`,
    :meth:`initial_state`, :meth:`warp_mj_model`, :meth:`make_env` or :meth:`info_success` when the
    env needs them. Instances are cheap; the reference env is built lazily on first use.

    Class attributes:
        env_id: the Gymnasium id this task reproduces.
        max_episode_steps: ``TimeLimit`` of ``gym.make(env_id)``; ``truncated = t >= max_episode_steps``.
        make_kwargs: keyword arguments for ``gym.make`` (e.g. kitchen ``tasks_to_complete``); set per
            instance by tasks that take constructor arguments.
        env_kwarg_names: the ``gym.make`` keyword arguments the task's constructor accepts (the
            ``task_kwargs`` of :func:`evaluation.evaluate`); empty for tasks that take none.
        batched_model_fields: MuJoCo Warp ``Model`` fields edited per world at reset.
        warp_sizes: contact/constraint buffer sizes for MuJoCo Warp.
    """

    env_id: ClassVar[str]
    max_episode_steps: ClassVar[int]
    make_kwargs: ClassVar[Mapping[str, Any]] = {}
    env_kwarg_names: ClassVar[tuple[str, ...]] = ()
    batched_model_fields: ClassVar[tuple[str, ...]] = ()
    warp_sizes: ClassVar[WarpSizes] = WarpSizes()

    def __getstate__(self) -> dict[str, Any]:
        # Worker processes of the gymnasium backend receive the task; they rebuild the env lazily.
        state = dict(self.__dict__)
        state.pop("reference_env", None)
        state.pop("_device_constants", None)
        return state

    def device_constant(self, value: Any, device: torch.device, dtype: torch.dtype | None = None) -> torch.Tensor:
        """A host constant of the task (a tensor, array or index list) on ``device``, copied once.

        The per-step functions read their constants through this, so that a step makes no host-to-device
        copy: such a copy would stall the host every step and cannot be captured in a CUDA graph.
        """
        cache: dict[tuple[int, str, Any], tuple[Any, torch.Tensor]] = self.__dict__.setdefault("_device_constants", {})
        key = (id(value), str(device), dtype)
        hit = cache.get(key)
        if hit is None or hit[0] is not value:
            tensor = torch.as_tensor(value)
            hit = cache[key] = (value, tensor.to(device=device, dtype=dtype or tensor.dtype))
        return hit[1]

    # ---- the Gymnasium side -------------------------------------------------------------------

    def make_env(self, **kwargs: Any) -> gym.Env:
        """The reference environment, ``gym.make(env_id, **make_kwargs)`` (with ``TimeLimit``)."""
        return gym.make(self.env_id, **{**self.make_kwargs, **kwargs})

    @cached_property
    def reference_env(self) -> gym.Env:
        """One reference env kept for its model, spaces and constants (never stepped here)."""
        return self.make_env()

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The MuJoCo model exactly as the env holds it after construction (env edits included)."""
        return self.reference_env.unwrapped.model

    @property
    def frame_skip(self) -> int:
        """Physics substeps per env step."""
        return int(self.reference_env.unwrapped.frame_skip)

    @property
    def dt(self) -> float:
        """Env step duration, ``opt.timestep * frame_skip``, as Gymnasium computes it."""
        return self.mj_model.opt.timestep * self.frame_skip

    @property
    def label(self) -> str:
        """The env id with the ``gym.make`` keyword arguments, e.g. ``FrankaKitchen-v1 (tasks_to_complete=[...])``."""
        if not self.make_kwargs:
            return self.env_id
        args = ", ".join(f"{key}={value!r}" for key, value in self.make_kwargs.items())
        return f"{self.env_id} ({args})"

    def config_key(self) -> Any:
        """A hashable value that is equal for two instances that build the same environment."""
        return ()

    @property
    def observation_space(self) -> gym.spaces.Box:
        """The flat observation space the task's :meth:`observation` produces (the env's own space
        for Box envs; kitchen: the ``"observation"`` entry of its ``Dict``)."""
        return self.reference_env.observation_space

    @property
    def env_observation_space(self) -> gym.Space:
        """The env's own observation space, exactly as ``gym.make`` builds it (kitchen: a ``Dict``)."""
        return self.reference_env.observation_space

    @property
    def has_dict_observation(self) -> bool:
        """Whether the env's own observations are a ``Dict`` (see :meth:`observation_dict`)."""
        return isinstance(self.env_observation_space, gym.spaces.Dict)

    def flat_env_observation(self, observation: Any) -> Any:
        """The flat part (:attr:`observation_space`) of an observation the Gymnasium env returned,
        one or a vector env's batch; the observation itself for Box envs."""
        return observation

    @classmethod
    def env_kwargs_for_observation(cls, leaves: Sequence[tuple[tuple[str, ...], tuple[int, ...]]]) -> dict[str, Any]:
        """The ``gym.make`` keyword arguments under which the env's ``Dict`` observation has these
        ``(key_path, shape)`` leaves (e.g. kitchen: the tasks named under ``achieved_goal``); ``{}``
        when the leaves say nothing about them (the default)."""
        return {}

    def d4rl_inapplicable_reason(self) -> str | None:
        """Why D4RL's normalised score does not apply to this configuration of the env (``None``: it
        applies, or the task has no D4RL reference)."""
        return None

    @property
    def action_space(self) -> gym.spaces.Box:
        """The env's single action space."""
        return self.reference_env.action_space

    @property
    def obs_dim(self) -> int:
        """Length of the flat observation vector."""
        return int(np.prod(self.observation_space.shape))

    @property
    def act_dim(self) -> int:
        """Length of the action vector."""
        return int(np.prod(self.action_space.shape))

    def warp_mj_model(self) -> mujoco.MjModel:
        """The model handed to ``mujoco_warp.put_model``.

        Defaults to :attr:`mj_model`. Override to work around MuJoCo Warp differences that do not
        change the physics (e.g. Adroit's duplicated contact pair, reference §4), keeping body
        masses and inertias and the env's edits.
        """
        return self.mj_model

    def info_success(self, info: Mapping[str, Any]) -> bool:
        """The per-step success flag read from a Gymnasium ``info`` dict (gymnasium backend)."""
        return False

    # ---- the reset distribution (host, float64) ----------------------------------------------

    @abc.abstractmethod
    def reset_model(self, rng: np.random.Generator) -> ResetSample:
        """Draw one episode's reset with ``rng`` in exactly the order and dtype the env's
        ``reset_model`` does (``rng`` is ``np.random.default_rng(seed)`` for ``reset(seed=seed)``)."""

    # ---- batched device functions --------------------------------------------------------------

    def initial_state(self, sim: Sim, extras: Mapping[str, torch.Tensor]) -> TaskState:
        """Per-world task state right after reset (``sim`` holds the reset state after ``forward``).

        ``extras`` holds :attr:`ResetSample.extras` stacked over worlds, on ``sim``'s device.
        """
        return dict(extras)

    def action_to_ctrl(
        self, action: torch.Tensor, sim: Sim, state: TaskState, t: torch.Tensor
    ) -> torch.Tensor:
        """Map ``(nworld, act_dim)`` actions to ``(nworld, nu)`` ctrl; identity by default (the
        locomotion envs pass the action unclipped, MuJoCo clamps it to ``ctrlrange``)."""
        return action

    def before_step(self, sim: Sim, state: TaskState) -> dict[str, torch.Tensor]:
        """Quantities ``transition`` needs from before the physics (e.g. ``x_position_before``).

        Returned tensors must be copies (the simulator arrays change in place)."""
        return {}

    @abc.abstractmethod
    def observation(self, sim: Sim, state: TaskState, t: torch.Tensor) -> torch.Tensor:
        """``(nworld, obs_dim)`` observations of the current state; ``t`` = steps done (0 at reset)."""

    def observation_dict(
        self, sim: Sim, state: TaskState, t: torch.Tensor, observation: torch.Tensor
    ) -> dict[str, Any]:
        """The env's ``Dict`` observation of every world (nested dicts of ``(nworld, ...)`` tensors
        with the env's keys), built around ``observation``, the flat part :meth:`observation` gave.

        Only tasks whose env has a ``Dict`` observation space (:attr:`has_dict_observation`) define it.
        """
        raise NotImplementedError(f"{self.env_id} has {type(self.env_observation_space).__name__} "
                                  "observations, not a Dict")

    @abc.abstractmethod
    def transition(
        self,
        sim: Sim,
        action: torch.Tensor,
        before: Mapping[str, torch.Tensor],
        state: TaskState,
        t: torch.Tensor,
    ) -> Transition:
        """Reward, termination and success after the physics of one env step.

        ``action`` is the policy's action as given to :meth:`action_to_ctrl` (costs use the raw
        action, as Gymnasium's do); ``t`` already counts this step.
        """

    # ---- helpers for subclasses -----------------------------------------------------------------

    @staticmethod
    def no_success(reference: torch.Tensor) -> torch.Tensor:
        """An all-False ``(nworld,)`` success tensor shaped like ``reference``'s first dimension."""
        return torch.zeros(reference.shape[0], dtype=torch.bool, device=reference.device)


def numpy_sum(x: torch.Tensor) -> torch.Tensor:
    """Sum over the last dim in the order NumPy's ``np.sum`` adds contiguous floats (``n <= 128``).

    NumPy sums fewer than 8 numbers one after another, and up to 128 with 8 interleaved partial
    sums combined as ``((r0+r1)+(r2+r3))+((r4+r5)+(r6+r7))`` plus the tail one by one. Rewards that
    call ``np.sum`` use this so that float64 formula checks agree bit for bit (and float32 costs
    round like Gymnasium's for float32 actions).
    """
    n = x.shape[-1]
    if n > 128:
        raise ValueError("numpy_sum emulates NumPy's order for at most 128 numbers")
    if n < 8:
        total = x[..., 0]
        for i in range(1, n):
            total = total + x[..., i]
        return total
    head = n - n % 8
    r = x[..., :8]
    for k in range(8, head, 8):
        r = r + x[..., k:k + 8]
    total = ((r[..., 0] + r[..., 1]) + (r[..., 2] + r[..., 3])) + ((r[..., 4] + r[..., 5]) + (r[..., 6] + r[..., 7]))
    for i in range(head, n):
        total = total + x[..., i]
    return total
