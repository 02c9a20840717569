"""Ensemble of action-value networks ``Q_theta(s, a)``: (|S|+|A|) -> 256 -> 256 -> 1 with swish."""

from __future__ import annotations

import torch
from torch import nn

from .ensemble import EnsembleMLP


class ActionValueEnsemble(nn.Module):
    """``E`` Q networks evaluated in one batched pass."""

    def __init__(
        self, obs_dim: int, act_dim: int, ensemble_size: int = 5, hidden: tuple[int, ...] = (256, 256)
    ) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.ensemble_size = obs_dim, act_dim, ensemble_size
        self.net = EnsembleMLP(ensemble_size, obs_dim + act_dim, hidden, 1, "swish")

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Per-member Q values.

        Args:
            obs: ``(E, ..., obs_dim)``.
            actions: ``(E, ..., act_dim)`` with the same middle dimensions.
        Returns:
            ``(E, ...)``.
        """
        return self.net(torch.cat([obs, actions], dim=-1)).squeeze(-1)

    def all_members(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Every member on the same ``(..., obs_dim)``/``(..., act_dim)`` inputs; returns ``(E, ...)``."""
        expand = lambda x: x.unsqueeze(0).expand(self.ensemble_size, *x.shape)  # noqa: E731
        return self(expand(obs), expand(actions))

    def min_members(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The paper's ensemble aggregation, ``min_e Q_e(s, a)``; returns ``(...)``."""
        return self.all_members(obs, actions).min(dim=0).values
