"""Any ``gymnasium.vector.VectorEnv`` as torch tensors on one device, with episode ends made explicit.

:class:`TorchVectorEnv` turns each of Gymnasium's three autoreset modes into the same step record: the
observation to act on next, the observation each transition really led to (the final one where an episode
ended, so truncated transitions can bootstrap from it), and which rows are real transitions. It also saves and
restores the state of the two vector envs this project trains on (:class:`evaluation.vector.WarpVectorEnv` and a
``SyncVectorEnv`` of MuJoCo envs), so that a resumed run continues exactly.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Iterator

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode

BACKENDS = ("auto", "warp", "gymnasium")


def resolve_backend(backend: str, device: torch.device) -> str:
    """``"auto"``: MuJoCo Warp on CUDA devices, Gymnasium (MuJoCo C) on the CPU."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "auto":
        return "warp" if device.type == "cuda" else "gymnasium"
    return backend


def make_vector_env(
    env_id: str,
    num_envs: int,
    backend: str = "auto",
    device: str | torch.device = "cpu",
    max_episode_steps: int | None = None,
) -> gym.vector.VectorEnv:
    """``num_envs`` copies of a registered task (``evaluation.tasks``) with autoreset disabled.

    ``backend="warp"``: one :class:`~evaluation.vector.WarpVectorEnv` on ``device`` (``"cuda"`` means
    ``"cuda:0"``); ``"gymnasium"``: a ``SyncVectorEnv`` of Gymnasium's MuJoCo C envs in this process.
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    device = torch.device(device)
    backend = resolve_backend(backend, device)
    from evaluation.tasks import get_task

    task = get_task(env_id)
    if backend == "warp":
        from evaluation.vector import WarpVectorEnv

        warp_device = "cpu" if device.type == "cpu" else f"cuda:{device.index or 0}"
        return WarpVectorEnv(task, num_envs, device=warp_device, autoreset_mode=AutoresetMode.DISABLED,
                             max_episode_steps=max_episode_steps)
    from evaluation.gym_backend import make_vector_env as make_gym_vector_env

    return make_gym_vector_env(task, num_envs, mode="sync", max_episode_steps=max_episode_steps)


def _warp_vector_env_type() -> type | None:
    try:
        from evaluation.vector import WarpVectorEnv
    except ImportError:
        return None
    return WarpVectorEnv


def _is_warp(env: gym.vector.VectorEnv) -> bool:
    cls = _warp_vector_env_type()
    return cls is not None and isinstance(env, cls)


@contextlib.contextmanager
def device_stream(env: gym.vector.VectorEnv) -> Iterator[None]:
    """Make the Warp env's CUDA stream the current one (a ``WarpBatchEnv`` on CUDA simulates on a stream of
    its own), so that the training loop and the simulation share one stream and need no cross-stream waits."""
    stream = getattr(getattr(env, "env", None), "_torch_stream", None) if _is_warp(env) else None
    if stream is None:
        yield
        return
    with torch.cuda.stream(stream):
        yield


@dataclass
class VecStep:
    """One vector step, all tensors on the training device with the sub-envs as leading dimension.

    Attributes:
        obs: observations to act on next (a fresh episode's first observation where one ended).
        next_obs: the observation each transition led to (the final observation where an episode ended).
        reward: float32 rewards.
        terminated: the transition reached a terminal state.
        truncated: the episode was cut (time limit, or a non-finite simulator state) without a terminal state.
        valid: rows that are real transitions: False for ``NEXT_STEP`` reset steps and non-finite ones.
    """

    obs: torch.Tensor
    next_obs: torch.Tensor
    reward: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    valid: torch.Tensor

    @property
    def done(self) -> torch.Tensor:
        """Real transitions that ended their episode."""
        return (self.terminated | self.truncated) & self.valid


class TorchVectorEnv:
    """Wraps a vector env: actions in, :class:`VecStep` out, as tensors on ``device``.

    With ``AutoresetMode.DISABLED`` it resets the sub-envs that ended right after the step (so no step is
    wasted), unless ``auto_reset`` is False (then the caller resets them, with seeds of its choice); with ``NEXT_STEP`` the reset step's row is marked invalid; with ``SAME_STEP`` the final
    observation comes from ``info["final_obs"]``.
    """

    def __init__(self, env: gym.vector.VectorEnv, device: str | torch.device, auto_reset: bool = True) -> None:
        self.env = env
        self.auto_reset = auto_reset
        self.device = torch.device(device)
        self.num_envs = int(env.num_envs)
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"SAC needs a Box action space, got {space}")
        obs_space = env.single_observation_space
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise TypeError(f"SAC needs flat Box observations, got {obs_space}")
        self.obs_dim, self.act_dim = int(obs_space.shape[0]), int(np.prod(space.shape))
        low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(f"SAC needs a bounded action space, got [{low}, {high}]")
        self.action_low = torch.as_tensor(low, dtype=torch.float32, device=self.device)
        self.action_high = torch.as_tensor(high, dtype=torch.float32, device=self.device)
        self.mode = AutoresetMode(env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP))
        self.is_warp = _is_warp(env)
        self._tensor_io = self.is_warp
        self._prev_done = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    def _tensor(self, x: Any, dtype: torch.dtype) -> torch.Tensor:
        return torch.as_tensor(x if isinstance(x, torch.Tensor) else np.asarray(x), device=self.device).to(dtype)

    def scale_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Map [-1, 1] onto the action box."""
        return self.action_low + 0.5 * (actions + 1.0) * (self.action_high - self.action_low)

    def reset(self, seed: int | list[int | None] | None = None, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Reset all sub-envs (or those in ``mask``); returns the observations of all sub-envs."""
        options = None
        if mask is not None:
            options = {"reset_mask": mask.detach().cpu().numpy().astype(np.bool_)}
        obs, _ = self.env.reset(seed=seed, options=options)
        if mask is None:
            self._prev_done.zero_()
        return self._tensor(obs, torch.float32)

    def step(self, actions: torch.Tensor) -> VecStep:
        """Step every sub-env with ``actions`` (in the env's units)."""
        sent: Any = actions if self._tensor_io else actions.detach().cpu().numpy()
        obs, reward, terminated, truncated, info = self.env.step(sent)
        obs_t = self._tensor(obs, torch.float32)
        reward_t = self._tensor(reward, torch.float32)
        terminated_t = self._tensor(terminated, torch.bool)
        truncated_t = self._tensor(truncated, torch.bool)
        valid = torch.isfinite(obs_t).all(dim=1) & torch.isfinite(reward_t)
        for key in ("nonfinite", "eval_nonfinite"):
            if key in info:
                valid &= ~self._tensor(info[key], torch.bool)
        next_obs = obs_t
        if self.mode == AutoresetMode.NEXT_STEP:
            valid &= ~self._prev_done
            self._prev_done = terminated_t | truncated_t
        elif self.mode == AutoresetMode.SAME_STEP:
            ended = np.flatnonzero(np.asarray(info.get("_final_obs", np.zeros(self.num_envs, bool))))
            if ended.size:
                next_obs = obs_t.clone()
                finals = np.stack([np.asarray(info["final_obs"][i], dtype=np.float32) for i in ended])
                next_obs[torch.as_tensor(ended, device=self.device)] = torch.as_tensor(finals, device=self.device)
        elif self.mode == AutoresetMode.DISABLED:
            ended = terminated_t | truncated_t
            if self.auto_reset and bool(ended.any()):
                next_obs = obs_t.clone()
                obs_t = self.reset(mask=ended)
        return VecStep(obs=obs_t, next_obs=next_obs, reward=torch.where(valid, reward_t, 0.0),
                       terminated=terminated_t, truncated=truncated_t, valid=valid)

    def close(self) -> None:
        self.env.close()

    # ---- exact resume ----------------------------------------------------------------------------

    @property
    def state_supported(self) -> bool:
        """Whether :meth:`capture_state` knows this env type."""
        return self.is_warp or (isinstance(self.env, gym.vector.SyncVectorEnv)
                                and all(_mujoco_env(e) for e in self.env.envs))

    def capture_state(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]] | None:
        """The sub-envs' simulator state, step counters and reset generators (``None`` for env types
        whose state is not known here; a resumed run then starts fresh episodes)."""
        if not self.state_supported:
            return None
        env_tensors, meta = _capture_warp(self.env) if self.is_warp else _capture_sync_mujoco(self.env)
        return {"adapter.prev_done": self._prev_done.cpu(), **env_tensors}, meta

    def restore_state(self, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
        """Put back what :meth:`capture_state` saved (the env must have been reset once)."""
        kind = meta.get("kind")
        expected = "warp" if self.is_warp else "sync-mujoco"
        if kind != expected:
            raise ValueError(f"saved env state is of kind {kind!r}, this env is {expected!r}")
        if int(meta.get("num_envs", -1)) != self.num_envs:
            raise ValueError(f"saved env state has {meta.get('num_envs')} sub-envs, this env {self.num_envs}")
        self._prev_done = tensors["adapter.prev_done"].to(self.device)
        if self.is_warp:
            _restore_warp(self.env, tensors, meta)
        else:
            _restore_sync_mujoco(self.env, tensors, meta)


# ---- env-specific state --------------------------------------------------------------------------------

_WARP_STATE_FIELDS = ("qpos", "qvel", "act", "qacc_warmstart", "time", "ctrl")
_MUJOCO_STATE_FIELDS = ("qpos", "qvel", "act", "qacc_warmstart", "ctrl", "time")


def _rng_state(rng: np.random.Generator | None) -> dict[str, Any] | None:
    return None if rng is None else rng.bit_generator.state


def _rng_from_state(state: dict[str, Any] | None) -> np.random.Generator | None:
    if state is None:
        return None
    rng = np.random.default_rng()
    rng.bit_generator.state = state
    return rng


def _capture_warp(env: Any) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Physics state fields, step counters, observations, task state and per-world reset generators. The
    kinematics are not saved: the locomotion tasks read only these fields between steps."""
    batch = env.env
    tensors = {f"warp.data.{name}": batch.sim.data(name).detach().cpu().clone() for name in _WARP_STATE_FIELDS}
    tensors["warp.t"] = batch.t.cpu()
    tensors["warp.obs"] = batch.obs.cpu()
    tensors["warp.needs_reset"] = env._needs_reset.cpu()
    tensors.update({f"warp.state.{k}": v.cpu() for k, v in batch.state.items()})
    tensors.update({f"warp.extras.{k}": v.cpu() for k, v in batch._extras.items()})
    for name in batch.task.batched_model_fields:
        tensors[f"warp.model.{name}"] = batch.sim.model(name).detach().cpu().clone()
    meta = {"kind": "warp", "num_envs": int(env.num_envs), "rngs": [_rng_state(r) for r in batch._rngs],
            "started": bool(env._started)}
    return tensors, meta


def _restore_warp(env: Any, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    batch = env.env
    dev = batch.device
    with batch.stream_scope():
        for name in _WARP_STATE_FIELDS:
            batch.sim.data(name).copy_(tensors[f"warp.data.{name}"].to(dev))
        for name in batch.task.batched_model_fields:
            batch.sim.model(name).copy_(tensors[f"warp.model.{name}"].to(dev))
        batch.t = tensors["warp.t"].to(dev)
        batch.obs = tensors["warp.obs"].to(dev)
        batch.state = {k[len("warp.state."):]: v.to(dev) for k, v in tensors.items() if k.startswith("warp.state.")}
        batch._extras = {k[len("warp.extras."):]: v.to(dev) for k, v in tensors.items()
                         if k.startswith("warp.extras.")}
    batch.synchronize()
    env._needs_reset = tensors["warp.needs_reset"].to(dev)
    env._started = bool(meta["started"])
    batch._rngs = [_rng_from_state(s) for s in meta["rngs"]]


def _mujoco_env(env: gym.Env) -> bool:
    return hasattr(env.unwrapped, "data") and hasattr(env.unwrapped, "model")


def _time_limits(env: gym.Env) -> list[gym.Env]:
    found, layer = [], env
    while isinstance(layer, gym.Wrapper):
        if hasattr(layer, "_elapsed_steps"):
            found.append(layer)
        layer = layer.env
    return found


def _capture_sync_mujoco(env: gym.vector.SyncVectorEnv) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors: dict[str, torch.Tensor] = {}
    per_env = []
    for i, sub in enumerate(env.envs):
        data = sub.unwrapped.data
        for name in _MUJOCO_STATE_FIELDS:
            tensors[f"sync.{i}.{name}"] = torch.from_numpy(np.array(getattr(data, name), dtype=np.float64).reshape(-1))
        per_env.append({"np_random": _rng_state(sub.unwrapped.np_random),
                        "elapsed_steps": [w._elapsed_steps for w in _time_limits(sub)]})
    return tensors, {"kind": "sync-mujoco", "num_envs": int(env.num_envs), "envs": per_env}


def _restore_sync_mujoco(env: gym.vector.SyncVectorEnv, tensors: dict[str, torch.Tensor],
                         meta: dict[str, Any]) -> None:
    for i, (sub, saved) in enumerate(zip(env.envs, meta["envs"], strict=True)):
        data = sub.unwrapped.data
        for name in _MUJOCO_STATE_FIELDS:
            value = tensors[f"sync.{i}.{name}"].numpy()
            if name == "time":
                data.time = float(value[0])
            else:
                getattr(data, name)[:] = value.reshape(getattr(data, name).shape)
        sub.unwrapped.np_random.bit_generator.state = saved["np_random"]
        for wrapper, steps in zip(_time_limits(sub), saved["elapsed_steps"], strict=True):
            wrapper._elapsed_steps = steps
