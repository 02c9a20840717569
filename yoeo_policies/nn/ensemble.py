"""Ensembles of MLPs evaluated as batched tensors: one batched matmul per layer for all members."""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from torch import nn

from ..config import is_count

ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "relu": torch.relu,
    "swish": nn.functional.silu,
    "tanh": torch.tanh,
}


MIN_ROWS_PER_SPLIT = 128  # a weight-gradient split over fewer batch rows than this costs more than it spreads


def weight_grad_splits_for(rows: int, max_splits: int) -> int:
    """How many parts the ``rows`` of a batch are split into for the weight gradient: the largest divisor of
    ``rows`` up to ``max_splits`` that leaves at least :data:`MIN_ROWS_PER_SPLIT` rows per part (1: no split)."""
    for splits in range(max(1, max_splits), 1, -1):
        if rows % splits == 0 and rows // splits >= MIN_ROWS_PER_SPLIT:
            return splits
    return 1


class _SplitWeightGradBmm(torch.autograd.Function):
    """``bmm(x, weight)`` whose weight gradient sums ``splits`` partial products over row blocks of the batch.

    ``dW_e = x_e^T g_e`` reduces over the batch rows. For the ensembles' small layers (256x256 and smaller, a few
    thousand rows per member) one batched matmul has too few output tiles to occupy a GPU, each tile looping over
    every row; as ``E * splits`` matmuls over ``rows / splits`` rows each, then a sum, it spreads over more of the
    GPU. The result is the same gradient summed in another order.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, splits: int) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(x, weight)
        ctx.splits = splits
        return torch.bmm(x, weight)

    @staticmethod
    def backward(  # type: ignore[override]
        ctx, grad: torch.Tensor
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:
        x, weight = ctx.saved_tensors
        grad_x = torch.bmm(grad, weight.transpose(1, 2)) if ctx.needs_input_grad[0] else None
        grad_weight = None
        if ctx.needs_input_grad[1]:
            members, rows, fan_in = x.shape
            splits, fan_out = ctx.splits, grad.shape[-1]
            parts = torch.bmm(x.reshape(members * splits, rows // splits, fan_in).transpose(1, 2),
                              grad.reshape(members * splits, rows // splits, fan_out))
            grad_weight = parts.view(members, splits, fan_in, fan_out).sum(dim=1)
        return grad_x, grad_weight, None


class EnsembleLinear(nn.Module):
    """``E`` independent affine maps applied to an ``(E, B, in)`` batch in one batched matmul.

    Kernels are Glorot-uniform and biases zero, as Keras ``Dense`` (the authors' code) initialises them.
    ``weight_grad_splits > 1`` computes the weight gradient in up to that many row blocks
    (:func:`weight_grad_splits_for`), a GPU occupancy switch that leaves the maths unchanged.
    """

    def __init__(self, ensemble_size: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.ensemble_size, self.in_features, self.out_features = ensemble_size, in_features, out_features
        self.weight_grad_splits = 1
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
        if self.weight_grad_splits > 1 and torch.is_grad_enabled() and self.weight.requires_grad:
            splits = weight_grad_splits_for(x.shape[1], self.weight_grad_splits)
            if splits > 1:
                return _SplitWeightGradBmm.apply(x, self.weight, splits) + self.bias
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


def set_weight_grad_splits(module: nn.Module, max_splits: int, max_fan_in: int | None = None) -> None:
    """Set ``weight_grad_splits`` of every :class:`EnsembleLinear` in ``module``.

    ``max_fan_in``: only layers with at most that many inputs are split (the others get 1), e.g. the first layers,
    whose few-column weight gradients make few thread blocks over all the batch's rows; ``None``: every layer.
    """
    if not is_count(max_splits, 1):
        raise ValueError(f"weight_grad_splits must be an integer >= 1, got {max_splits!r}")
    if max_fan_in is not None and not is_count(max_fan_in, 1):
        raise ValueError(f"weight_grad_split_max_fan_in must be an integer >= 1 or None, got {max_fan_in!r}")
    for layer in module.modules():
        if isinstance(layer, EnsembleLinear):
            narrow = max_fan_in is None or layer.in_features <= max_fan_in
            layer.weight_grad_splits = max_splits if narrow else 1


def kernels_and_biases(module: nn.Module) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
    """Split a module's parameters into kernels (weight decay applies) and biases (it does not)."""
    kernels, biases = [], []
    for name, param in module.named_parameters():
        (biases if name.endswith("bias") else kernels).append(param)
    return kernels, biases
