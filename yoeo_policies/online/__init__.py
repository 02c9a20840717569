"""Online SAC on vector environments (MuJoCo Warp on the GPU, or Gymnasium on the CPU): the behaviour
policies of the locomotion datasets.

Public surface::

    from yoeo_policies.online import OnlineTrainConfig, SACConfig, train_online
    result = train_online(OnlineTrainConfig(env_id="Hopper-v5", num_envs=1024), "runs/sac-hopper", device="cuda")
    from yoeo_policies.online import load_behaviour, sac_run_dir     # what dataset generation reads
"""

from __future__ import annotations

from .behaviour import BehaviourPolicies, load_behaviour, sac_run_dir
from .envs import TorchVectorEnv, VecStep, make_vector_env
from .evaluate import SnapshotReturns, evaluate_actors
from .replay import ReplayBuffer
from .sac import GraphedUpdates, SACAgent, SACConfig, SquashedGaussianActor, stack_actors
from .state_io import RunStateError
from .trainer import OnlineRunResult, OnlineTrainConfig, OnlineTrainer, plot_run, train_online

__all__ = [
    "BehaviourPolicies", "GraphedUpdates", "OnlineRunResult", "OnlineTrainConfig", "OnlineTrainer",
    "ReplayBuffer", "RunStateError", "SACAgent", "SACConfig", "SnapshotReturns", "SquashedGaussianActor",
    "TorchVectorEnv", "VecStep", "evaluate_actors", "load_behaviour", "make_vector_env", "plot_run",
    "sac_run_dir", "stack_actors", "train_online",
]
