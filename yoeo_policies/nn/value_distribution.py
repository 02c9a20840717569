"""Ensemble of implicit quantile networks ``Y_psi(s; tau)`` for the behaviour policy's state-value distribution."""

from __future__ import annotations

import math

import torch
from torch import nn

from .ensemble import EnsembleLinear, EnsembleMLP


class QuantileValueEnsemble(nn.Module):
    """``Y_psi(s; tau) = F_psi(E_psi(s) * T_psi(tau))`` for ``E`` members at once (paper, Appendix A).

    ``E_psi``: obs -> 256 -> 256 -> 64 (ReLU, linear output); ``T_psi``: ``[cos(pi i tau)]_{i<64}`` -> 64 + ReLU;
    ``F_psi``: 64 -> 256 -> 256 -> 1 (ReLU).
    """

    def __init__(
        self,
        obs_dim: int,
        ensemble_size: int = 5,
        hidden: tuple[int, ...] = (256, 256),
        feature_dim: int = 64,
        num_cosines: int = 64,
    ) -> None:
        super().__init__()
        self.obs_dim, self.ensemble_size = obs_dim, ensemble_size
        self.state_embedding = EnsembleMLP(ensemble_size, obs_dim, hidden, feature_dim, "relu")
        self.quantile_embedding = EnsembleLinear(ensemble_size, num_cosines, feature_dim)
        self.head = EnsembleMLP(ensemble_size, feature_dim, hidden, 1, "relu")
        self.register_buffer("cosine_frequencies", math.pi * torch.arange(num_cosines, dtype=torch.float32))

    def forward(self, obs: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """Quantiles at levels ``taus``.

        Args:
            obs: ``(E, B, obs_dim)``, member ``e`` reads ``obs[e]``.
            taus: ``(E, B, N)`` quantile levels in [0, 1].
        Returns:
            ``(E, B, N)`` quantile values.
        """
        members, batch, levels = taus.shape
        state_features = self.state_embedding(obs)  # (E, B, F)
        cosines = torch.cos(taus.unsqueeze(-1) * self.cosine_frequencies)  # (E, B, N, C)
        tau_features = torch.relu(self.quantile_embedding(cosines.reshape(members, batch * levels, -1)))
        joint = state_features.unsqueeze(2) * tau_features.reshape(members, batch, levels, -1)
        return self.head(joint).reshape(members, batch, levels)

    def quantile(self, obs: torch.Tensor, tau: float) -> torch.Tensor:
        """``Y_e(s; tau)`` for one fixed level; ``obs`` is ``(E, B, obs_dim)`` or ``(B, obs_dim)`` (shared). Returns ``(E, B)``."""
        if obs.dim() == 2:
            obs = obs.unsqueeze(0).expand(self.ensemble_size, -1, -1)
        taus = torch.full((obs.shape[0], obs.shape[1], 1), tau, device=obs.device, dtype=obs.dtype)
        return self(obs, taus).squeeze(-1)
