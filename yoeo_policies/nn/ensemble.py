"""Ensembles of MLPs evaluated as batched tensors: one batched matmul per layer for all members."""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from torch import nn

ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "relu": torch.relu,
    "swish": nn.functional.silu,
    "tanh": torch.tanh,
}


class EnsembleLinear(nn.Module):
    """``E`` independent affine maps applied to an ``(E, B, in)`` batch in one batched matmul.

    Kernels are Glorot-uniform and biases zero, as Keras ``Dense`` (the authors' code) initialises them.
    """

    def __init__(self, ensemble_size: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.ensemble_size, self.in_features, self.out_features = ensemble_size, in_features, out_features
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(ensemble_size, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        limit = math.sqrt(6.0 / (self.in_features + self.out_features))
        with torch.no_grad():
            self.weight.uniform_(-limit, limit)
            self.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # bmm then add rather than baddbmm: baddbmm first copies the broadcast bias into its output (a kernel
        # per layer), while a separate add fuses with the activation that follows under torch.compile.
        return torch.bmm(x, self.weight) + self.bias

    def extra_repr(self) -> str:
        return f"ensemble_size={self.ensemble_size}, in={self.in_features}, out={self.out_features}"


class EnsembleMLP(nn.Module):
    """``E`` MLPs of identical shape; input ``(E, B, in)``, output ``(E, B, out)``; the last layer is linear."""

    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        hidden: Sequence[int],
        out_features: int,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; known: {sorted(ACTIVATIONS)}")
        sizes = [in_features, *hidden, out_features]
        self.layers = nn.ModuleList(
            EnsembleLinear(ensemble_size, a, b) for a, b in zip(sizes[:-1], sizes[1:])
        )
        self.activation = ACTIVATIONS[activation]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        *lead, last = x.shape
        x = x.reshape(x.shape[0], -1, last)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):  # (slicing a ModuleList builds a new one at every call)
            x = layer(x) if i == last else self.activation(layer(x))
        return x.reshape(*lead, x.shape[-1])


def kernels_and_biases(module: nn.Module) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
    """Split a module's parameters into kernels (weight decay applies) and biases (it does not)."""
    kernels, biases = [], []
    for name, param in module.named_parameters():
        (biases if name.endswith("bias") else kernels).append(param)
    return kernels, biases
