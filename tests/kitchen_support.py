"""Helpers of the kitchen evaluation tests: a tiny policy reading the kitchen Dict observation, and a recorder."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from evaluation.tasks.kitchen import FrankaKitchen
from yoeo_policies.bc import BCConfig, BCLearner
from yoeo_policies.data.adapters import DictFlattenAdapter
from yoeo_policies.policies import BCPolicy


def tiny_policy(tasks: Sequence[str] | None = None, seed: int = 0) -> BCPolicy:
    """A small random BC network reading the kitchen Dict observation through a dict_flatten adapter."""
    task = FrankaKitchen(tasks)
    space = task.env_observation_space
    adapter = DictFlattenAdapter.from_space(space)
    torch.manual_seed(seed)
    learner = BCLearner(adapter.flat_dim, 9, BCConfig(hidden=(16,)))
    return BCPolicy(learner, env_id="FrankaKitchen-v1", observation_space=space, action_space=task.action_space,
                    adapter=adapter)


class Recording:
    """Wraps a policy, keeping what it was given (flattened by its adapter, as NumPy)."""

    def __init__(self, policy: BCPolicy) -> None:
        self.policy = policy
        self.adapter = policy.adapter
        self.observation_space = policy.observation_space
        self.action_space = policy.action_space
        self.inputs: list[object] = []

    def act(self, obs: Any) -> Any:
        self.inputs.append(obs)
        return self.policy.act(obs)

    def flat_inputs(self) -> list[np.ndarray]:
        out = []
        for obs in self.inputs[1:]:  # the first call is the probe on zeros
            flat = self.adapter(obs)
            out.append(flat.cpu().numpy() if isinstance(flat, torch.Tensor) else np.asarray(flat))
        return out
