"""yoeo-policies: YOEO (You Only Evaluate Once, Goo & Niekum 2021) for offline RL.

Public surface::

    from yoeo_policies import YOEOConfig, train
    from yoeo_policies.data import load_minari, load_d4rl_hdf5, from_arrays, NStepSampler
    from yoeo_policies.policies import ActorPolicy, NonParametricPolicy, Critic
"""

from __future__ import annotations

__version__ = "0.1.0"

from .config import ActionValueConfig, ActorConfig, NonParametricConfig, ValueConfig, YOEOConfig
from .trainer import TrainResult, train

__all__ = [
    "ActionValueConfig",
    "ActorConfig",
    "NonParametricConfig",
    "TrainResult",
    "ValueConfig",
    "YOEOConfig",
    "__version__",
    "train",
]
