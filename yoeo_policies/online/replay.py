"""A fixed-capacity ring buffer of transitions kept as tensors on the training device."""

from __future__ import annotations

from typing import Mapping

import torch

FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated")


class ReplayBuffer:
    """Transitions ``(s, a, r, s', terminated)`` in preallocated device tensors; the oldest are overwritten.

    ``next_obs`` is the observation the action led to, also where an episode was truncated (the final
    observation, not the next episode's first); ``terminated`` is 1.0 only for terminal states. Sampling is
    uniform over the stored rows and free of host synchronisation, so a CUDA graph can capture it.

    Args:
        capacity: rows kept.
        obs_dim / act_dim: flat sizes.
        device: where the tensors live.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: str | torch.device = "cpu") -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        self.device = torch.device(device)
        shapes = {"obs": (obs_dim,), "actions": (act_dim,), "rewards": (), "next_obs": (obs_dim,), "terminated": ()}
        self.storage = {name: torch.zeros((self.capacity, *shape), dtype=torch.float32, device=self.device)
                        for name, shape in shapes.items()}
        self.ptr = 0  # next row to write
        self.size = 0  # rows filled
        self._size_t = torch.zeros((), dtype=torch.float64, device=self.device)

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        valid: torch.Tensor | None = None,
    ) -> int:
        """Append a batch of transitions (rows where ``valid`` is False are skipped); returns rows written."""
        rows = {"obs": obs, "actions": actions, "rewards": rewards, "next_obs": next_obs, "terminated": terminated}
        n = int(obs.shape[0])
        for name, value in rows.items():
            expected = (n, *self.storage[name].shape[1:])
            if tuple(value.shape) != expected:
                raise ValueError(f"replay add: {name} has shape {tuple(value.shape)}, expected {expected}")
        if valid is not None and not bool(valid.all()):
            rows = {name: value[valid] for name, value in rows.items()}
            n = int(rows["obs"].shape[0])
        if n == 0:
            return 0
        if n > self.capacity:  # only the newest rows fit
            rows = {name: value[-self.capacity:] for name, value in rows.items()}
            self.ptr = (self.ptr + n - self.capacity) % self.capacity
            n = self.capacity
        index = (torch.arange(n, device=self.device) + self.ptr) % self.capacity
        for name, value in rows.items():
            self.storage[name].index_copy_(0, index, value.to(device=self.device, dtype=torch.float32))
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)
        self._size_t.fill_(self.size)
        return n

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """``batch_size`` rows drawn uniformly with replacement (the buffer must not be empty)."""
        u = torch.rand(batch_size, dtype=torch.float64, device=self.device, generator=generator)
        index = (u * self._size_t).long()
        return {name: value[index] for name, value in self.storage.items()}

    def ordered(self) -> dict[str, torch.Tensor]:
        """The stored rows, oldest first."""
        if self.size < self.capacity:
            return {name: value[:self.size] for name, value in self.storage.items()}
        order = (torch.arange(self.capacity, device=self.device) + self.ptr) % self.capacity
        return {name: value[order] for name, value in self.storage.items()}

    # ---- checkpointing ---------------------------------------------------------------------------

    def state(self) -> tuple[dict[str, torch.Tensor], dict[str, int]]:
        """(tensors of the filled rows, ``{"ptr", "size", "capacity"}``) for a checkpoint."""
        tensors = {name: value[:self.size].detach().to("cpu").contiguous() for name, value in self.storage.items()}
        return tensors, {"ptr": self.ptr, "size": self.size, "capacity": self.capacity}

    def load_state(self, tensors: Mapping[str, torch.Tensor], meta: Mapping[str, int]) -> None:
        """Restore what :meth:`state` returned (same capacity and dimensions)."""
        if int(meta["capacity"]) != self.capacity:
            raise ValueError(f"replay checkpoint has capacity {meta['capacity']}, this buffer {self.capacity}")
        size, ptr = int(meta["size"]), int(meta["ptr"])
        for name in FIELDS:
            value = tensors.get(name)
            expected = (size, *self.storage[name].shape[1:])
            if value is None or tuple(value.shape) != expected:
                got = None if value is None else tuple(value.shape)
                raise ValueError(f"replay checkpoint field {name!r} has shape {got}, expected {expected}")
            self.storage[name][:size] = value.to(self.device)
        self.size, self.ptr = size, ptr
        self._size_t.fill_(size)
