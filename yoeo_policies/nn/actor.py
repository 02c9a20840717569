"""The deterministic actor ``pi_phi``: obs -> 256 -> 256 -> act with swish and a tanh squash to [-1, 1]."""

from __future__ import annotations

import torch
from torch import nn

from .ensemble import EnsembleMLP


class DeterministicActor(nn.Module):
    """``pi_phi(s) = tanh(MLP(s))`` in the normalised action box [-1, 1]^|A|."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256)) -> None:
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.net = EnsembleMLP(1, obs_dim, hidden, act_dim, "swish")

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs`` of shape ``(..., obs_dim)``; returns ``(..., act_dim)``."""
        return torch.tanh(self.net(obs.unsqueeze(0)).squeeze(0))
