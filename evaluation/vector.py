"""The Warp batch exposed as a ``gymnasium.vector.VectorEnv`` (torch tensors on the Warp device)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from evaluation.tasks import get_task
from evaluation.tasks.base import Task, WarpSizes
from evaluation.warp_env import WarpBatchEnv


class WarpVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of a task on MuJoCo Warp behind the Gymnasium vector API.

    Observations, rewards, terminations and truncations are torch tensors on the Warp device
    (float32 observations and rewards); actions may be a tensor or an array. ``reset(seed=s)`` seeds
    sub-env ``i`` with ``s + i`` exactly as :class:`gymnasium.vector.SyncVectorEnv` does, so sub-env
    ``i`` starts where ``gym.make(task).reset(seed=s + i)`` does. Autoreset modes ``NEXT_STEP``
    (Gymnasium's default) and ``DISABLED`` (reset with ``options={"reset_mask": mask}``) are supported.
    ``info`` carries ``success``, ``nonfinite`` and ``overflow`` (MuJoCo Warp bitmask) per sub-env; a
    sub-env whose state goes non-finite is reported truncated.

    Args:
        task: task name or :class:`~evaluation.tasks.base.Task`.
        num_envs: number of worlds.
        device: Warp device; ``None`` picks CUDA when available.
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` or ``AutoresetMode.DISABLED``.
        max_episode_steps: truncation limit; defaults to the task's.
        sizes: MuJoCo Warp buffer sizes; defaults to the task's.
    """

    def __init__(
        self,
        task: str | Task,
        num_envs: int,
        device: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        max_episode_steps: int | None = None,
        sizes: WarpSizes | None = None,
    ) -> None:
        self.task = get_task(task)
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED):
            raise ValueError(f"autoreset mode {mode} is not supported (use NEXT_STEP or DISABLED)")
        self.env = WarpBatchEnv(self.task, num_envs, device=device, sizes=sizes,
                                max_episode_steps=max_episode_steps)
        self.num_envs = self.env.nworld
        self.device = self.env.device
        self.autoreset_mode = mode
        self.metadata = {"autoreset_mode": mode}
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (self.task.obs_dim,), np.float32)
        self.single_action_space = self.task.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._needs_reset = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        self._started = False

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[torch.Tensor, dict[str, Any]]:
        """Reset all sub-envs, or those in ``options["reset_mask"]``."""
        mask = None if options is None else options.get("reset_mask")
        if mask is not None:
            mask = torch.as_tensor(np.asarray(mask.cpu() if isinstance(mask, torch.Tensor) else mask,
                                              dtype=bool), device=self.device)
        obs = self.env.reset(seeds=seed, mask=mask)
        if mask is None:
            self._needs_reset.zero_()
        else:
            self._needs_reset &= ~mask
        self._started = True
        return obs.clone(), {}

    def step(
        self, actions: torch.Tensor | np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
        """One step of every sub-env (``NEXT_STEP``: sub-envs done last step are reset instead)."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        actions = torch.as_tensor(actions, device=self.device, dtype=torch.float32)
        if tuple(actions.shape) != (self.num_envs, self.task.act_dim):
            raise ValueError(f"actions must have shape {(self.num_envs, self.task.act_dim)}, got {tuple(actions.shape)}")
        resetting = self._needs_reset.clone()
        if self.autoreset_mode == AutoresetMode.DISABLED and bool(resetting.any()):
            raise RuntimeError("sub-envs that ended must be reset (options={'reset_mask': ...}) before stepping")
        out = self.env.step(actions, active=~resetting)
        truncated = out.truncated | out.nonfinite
        if bool(resetting.any()):
            self.env.reset(mask=resetting)
        self._needs_reset = out.terminated | truncated
        # The env's step outputs are buffers its next step overwrites (a captured step), so hand out copies.
        info = {"success": out.success.clone(), "nonfinite": out.nonfinite.clone(), "overflow": out.overflow.clone()}
        return self.env.obs.clone(), out.reward.clone(), out.terminated.clone(), truncated, info
