"""Several actor-network policies of one shape acting as one batched pass, for packed evaluations.

A packed evaluation (K policies x N episodes in one simulator batch) calls every policy on its block of worlds at
every step. For K small MLPs that is K times the same few kernels; stacked, the K networks become one ensemble
(:class:`~yoeo_policies.nn.EnsembleMLP`, one batched matmul per layer) and the K calls one.

:class:`~yoeo_policies.policies.ActorPolicy` and :class:`~yoeo_policies.policies.BCPolicy` stack with each other
when their networks, devices, action spaces and observation adapters agree: both are ``tanh(MLP((s - mu) /
sigma))`` (the YOEO actor with ``mu = 0``, ``sigma = 1``). :func:`stack_key` says which policies stack, and
:class:`StackedActorPolicies` is the stacked policy.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any, Hashable, Mapping, Sequence

import numpy as np
import torch

from .data.adapters import IdentityAdapter
from .nn import DeterministicActor, EnsembleMLP

if TYPE_CHECKING:
    from .policies import _Policy


def _actor_parts(policy: "_Policy") -> tuple[DeterministicActor, torch.Tensor | None, torch.Tensor | None] | None:
    """The actor network of ``policy`` and its input standardisation (``None``: none), or ``None`` when
    ``policy`` acts through something else."""
    from .policies import ActorPolicy, BCPolicy

    # exact classes: a subclass may act otherwise (BCPolicy holds a BCLearner, which its constructor checks)
    if type(policy) is ActorPolicy:
        return policy.learner.actor, None, None
    if type(policy) is BCPolicy:
        return policy.learner.actor, policy.learner.obs_mean, policy.learner.obs_std
    return None


def stack_key(policy: "_Policy") -> Hashable | None:
    """Equal for policies that :class:`StackedActorPolicies` can evaluate as one pass; ``None`` for a policy that
    does not act through an actor network (e.g. the non-parametric policy)."""
    parts = _actor_parts(policy)
    if parts is None:
        return None
    actor = parts[0]
    weight = actor.net.layers[0].weight
    space = policy.action_space
    return (
        "tanh-mlp-swish",
        str(weight.device),
        str(weight.dtype),
        tuple(tuple(layer.weight.shape[1:]) for layer in actor.net.layers),
        # identity adapters pass flat observations through whatever dimension they record
        "identity" if isinstance(policy.adapter, IdentityAdapter)
        else json.dumps(policy.adapter.to_json(), sort_keys=True),
        str(np.dtype(space.dtype)),
        np.asarray(space.low, dtype=np.float64).tobytes(),
        np.asarray(space.high, dtype=np.float64).tobytes(),
    )


class StackedActorPolicies:
    """``K`` actor-network policies (:func:`stack_key` equal) acting as one ensemble of ``K`` MLPs.

    ``act(obs_batch)`` takes the policies' observations one block after another: ``(K * n, obs_dim)`` rows (or a
    ``Dict`` observation whose leaves have ``K * n`` rows), block ``k`` for policy ``k``, and returns their actions
    in the same order, as each policy's own ``act`` on its block would (equal up to float rounding). NumPy in
    gives NumPy out, torch in gives float32 torch out on the networks' device. The weights are copied when it is
    built: later changes to the policies do not reach it.

    Raises:
        ValueError: no policies, or policies that do not stack (different :func:`stack_key`).
    """

    #: One fixed sequence of device ops per call (no host reads): the warp backend may record it in a CUDA graph.
    cuda_graph_safe = True

    def __init__(self, policies: Sequence["_Policy"]) -> None:
        policies = list(policies)
        if not policies:
            raise ValueError("StackedActorPolicies needs at least one policy")
        keys = [stack_key(p) for p in policies]
        if keys[0] is None or any(k != keys[0] for k in keys):
            kinds = sorted({type(p).__name__ for p in policies})
            raise ValueError(f"these policies ({', '.join(kinds)}) do not stack: they need actor networks of one "
                             "shape on one device, one action space and one observation adapter")
        first = policies[0]
        parts = [_actor_parts(p) for p in policies]
        actor = parts[0][0]  # type: ignore[index]
        sizes = [actor.net.layers[0].in_features] + [layer.out_features for layer in actor.net.layers]
        weight = actor.net.layers[0].weight
        self.size = len(policies)
        self.obs_dim, self.act_dim = sizes[0], sizes[-1]
        self.net = EnsembleMLP(self.size, sizes[0], sizes[1:-1], sizes[-1], "swish").to(weight.device, weight.dtype)
        self.net.requires_grad_(False)
        with torch.no_grad():
            for i, layer in enumerate(self.net.layers):
                layer.weight.copy_(torch.cat([p[0].net.layers[i].weight for p in parts]))  # type: ignore[index]
                layer.bias.copy_(torch.cat([p[0].net.layers[i].bias for p in parts]))  # type: ignore[index]

        def stacked(index: int, fill: float) -> torch.Tensor:
            rows = [torch.full((self.obs_dim,), fill, device=weight.device, dtype=weight.dtype)
                    if p[index] is None else p[index].to(weight.dtype) for p in parts]  # type: ignore[index]
            return torch.stack(rows).unsqueeze(1)  # (K, 1, obs_dim)

        self.obs_mean, self.obs_std = stacked(1, 0.0), stacked(2, 1.0)
        self.names = [getattr(p, "name", None) or type(p).__name__ for p in policies]
        self.env_id = first.env_id
        self.observation_space, self.action_space = first.observation_space, first.action_space
        self.adapter = first.adapter
        self._actions = first._actions

    @property
    def device(self) -> torch.device:
        """The device of the stacked networks."""
        return self.net.layers[0].weight.device

    def _normalised(self, obs: torch.Tensor) -> torch.Tensor:
        rows = obs.shape[0]
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim or rows % self.size:
            raise ValueError(f"stacked policies need ({self.size} * n, {self.obs_dim}) observations, one block of n "
                             f"per policy; got shape {tuple(obs.shape)}")
        x = obs.to(self.net.layers[0].weight.dtype).reshape(self.size, rows // self.size, self.obs_dim)
        return torch.tanh(self.net((x - self.obs_mean) / self.obs_std)).reshape(rows, self.act_dim)

    @torch.no_grad()
    def act(self, obs_batch: Any) -> np.ndarray | torch.Tensor:
        """Actions ``(K * n, act_dim)`` for the policies' blocks of observations (see the class docstring)."""
        flat = self.adapter(obs_batch) if isinstance(obs_batch, Mapping) else obs_batch
        if isinstance(flat, torch.Tensor):
            return self._actions.to_env_torch(self._normalised(flat.to(self.device)))
        tensor = torch.from_numpy(np.asarray(flat, dtype=np.float32)).to(self.device)
        return self._actions.to_env_numpy(self._normalised(tensor).float().cpu().numpy())
