"""Network definitions: batched ensembles, the quantile value ensemble, the Q ensemble and the actor."""

from .action_value import ActionValueEnsemble
from .actor import DeterministicActor
from .ensemble import EnsembleLinear, EnsembleMLP, kernels_and_biases, set_weight_grad_splits, weight_grad_splits_for
from .value_distribution import QuantileValueEnsemble

__all__ = [
    "ActionValueEnsemble",
    "DeterministicActor",
    "EnsembleLinear",
    "EnsembleMLP",
    "QuantileValueEnsemble",
    "kernels_and_biases",
    "set_weight_grad_splits",
    "weight_grad_splits_for",
]
