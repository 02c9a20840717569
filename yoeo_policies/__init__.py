"""yoeo-policies: YOEO (You Only Evaluate Once, Goo & Niekum 2021) for offline RL.

Public surface::

    from yoeo_policies import YOEOConfig, train
    from yoeo_policies import BCConfig, train_bc   # the behaviour-cloning baseline (YOEO's actor network)
    from yoeo_policies.data import load_minari, load_d4rl_hdf5, from_arrays, NStepSampler
    from yoeo_policies.policies import ActorPolicy, NonParametricPolicy, Critic, BCPolicy
    from yoeo_policies import load_policy          # directory, registry id org/name[@rev], or the Hub
    from yoeo_policies.registry import Registry    # publish checkpoints with their scores
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

from .bc import BCConfig, BCResult, train_bc
from .config import ActionValueConfig, ActorConfig, NonParametricConfig, ValueConfig, YOEOConfig
from .trainer import TrainResult, train

__all__ = [
    "ActionValueConfig",
    "ActorConfig",
    "BCConfig",
    "BCResult",
    "NonParametricConfig",
    "TrainResult",
    "ValueConfig",
    "YOEOConfig",
    "__version__",
    "load_policy",
    "train",
    "train_bc",
]


def __getattr__(name: str) -> Any:
    # load_policy lives in the registry subpackage, imported on first use only
    if name == "load_policy":
        from .registry import load_policy

        return load_policy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
