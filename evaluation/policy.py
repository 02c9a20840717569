"""Adapting a policy (``act(obs_batch)`` or a plain callable) and checking it against a task."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from evaluation.tasks.base import Task


class PolicyMismatchError(ValueError):
    """The policy's declared spaces do not match the task's."""


class InvalidActionError(ValueError):
    """A policy returned actions of the wrong shape or non-finite values."""


class PolicyAdapter:
    """Calls a policy on a batch of observations and hands back actions of the same kind.

    The policy is any object with ``act(obs_batch)``, or a plain callable. It receives a torch tensor
    (on the simulator's device) from the ``warp`` backend and a NumPy array from the ``gymnasium``
    backend; it may answer with either kind, which is converted to the caller's kind and device.
    """

    def __init__(self, policy: Any, name: str) -> None:
        act = getattr(policy, "act", None)
        if callable(act):
            self._act: Callable[[Any], Any] = act
        elif callable(policy):
            self._act = policy
        else:
            raise TypeError(f"policy {name!r} has no act(obs_batch) method and is not callable")
        self.policy = policy
        self.name = name

    def check_spaces(self, task: Task) -> None:
        """Compare the policy's optional ``observation_space``/``action_space`` with the task's."""
        for attr, expected in (("observation_space", task.observation_space),
                               ("action_space", task.action_space)):
            declared = getattr(self.policy, attr, None)
            if declared is None:
                continue
            shape = tuple(getattr(declared, "shape", ()) or ())
            if shape != tuple(expected.shape):
                raise PolicyMismatchError(
                    f"policy {self.name!r} has {attr} of shape {shape}, but {task.env_id} has {tuple(expected.shape)}"
                )
            low, high = getattr(declared, "low", None), getattr(declared, "high", None)
            if attr == "action_space" and low is not None and high is not None and not (
                np.allclose(low, expected.low) and np.allclose(high, expected.high)
            ):
                raise PolicyMismatchError(
                    f"policy {self.name!r} has action bounds [{np.min(low)}, {np.max(high)}], "
                    f"but {task.env_id} has [{np.min(expected.low)}, {np.max(expected.high)}]"
                )

    def act_torch(self, obs: torch.Tensor) -> torch.Tensor:
        """Actions for a torch batch, as a float tensor on ``obs``'s device."""
        with torch.no_grad():
            out = self._act(obs)
        if isinstance(out, torch.Tensor):
            out = out.detach()
        else:
            out = torch.as_tensor(np.asarray(out))
        out = out.to(device=obs.device)
        return out if out.is_floating_point() else out.to(torch.float32)

    def act_numpy(self, obs: np.ndarray) -> np.ndarray:
        """Actions for a NumPy batch, as a NumPy float array."""
        with torch.no_grad():
            out = self._act(obs)
        if isinstance(out, torch.Tensor):
            out = out.detach().cpu().numpy()
        out = np.asarray(out)
        return out if np.issubdtype(out.dtype, np.floating) else out.astype(np.float32)


def check_action_shape(actions: Any, batch: int, act_dim: int, policy: str, task: Task) -> None:
    """Refuse a batch of actions whose shape is not ``(batch, act_dim)``."""
    shape = tuple(actions.shape)
    if shape != (batch, act_dim):
        raise InvalidActionError(
            f"policy {policy!r} returned actions of shape {shape} for {batch} observations; "
            f"{task.env_id} needs ({batch}, {act_dim})"
        )


def nonfinite_action_error(policy: str, task: Task, step: int, episodes: list[int]) -> InvalidActionError:
    """The error for NaN/inf actions of the given episodes at ``step`` (raised before simulating)."""
    shown = ", ".join(map(str, episodes[:10])) + (" ..." if len(episodes) > 10 else "")
    return InvalidActionError(
        f"policy {policy!r} returned NaN or infinite actions on {task.env_id} at step {step} "
        f"for episode(s) {shown}; nothing was simulated with them"
    )


def probe(adapter: PolicyAdapter, task: Task, batch: int, device: torch.device | None) -> None:
    """Call the policy once on zero observations to refuse bad output before any simulation."""
    if device is None:
        actions: Any = adapter.act_numpy(np.zeros((batch, task.obs_dim), dtype=np.float64))
        finite = bool(np.isfinite(actions).all()) if actions.shape == (batch, task.act_dim) else True
    else:
        actions = adapter.act_torch(torch.zeros(batch, task.obs_dim, device=device))
        finite = bool(torch.isfinite(actions).all()) if tuple(actions.shape) == (batch, task.act_dim) else True
    check_action_shape(actions, batch, task.act_dim, adapter.name, task)
    if not finite:
        raise InvalidActionError(
            f"policy {adapter.name!r} returned NaN or infinite actions for zero observations of {task.env_id}"
        )
