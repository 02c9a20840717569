"""Soft Actor-Critic (Haarnoja et al. 2018) with automatic entropy tuning, as batched tensors.

The update follows cleanrl's ``sac_continuous_action.py``: twin Q networks with soft (Polyak) target copies, a
tanh-squashed Gaussian actor, the temperature ``alpha`` tuned towards a target entropy of ``-act_dim``. Both Q
networks run as one two-member ensemble (one batched matmul per layer); the actor is an ensemble of size one,
so ``K`` policy snapshots stack into one actor of ``K`` members and are evaluated together.

Actions inside the agent (replay buffer, Q inputs, log-probabilities) are the squashed values in [-1, 1]; the
trainer maps them affinely onto the environment's action box.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..nn.ensemble import EnsembleLinear, EnsembleMLP

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0

Batch = Mapping[str, torch.Tensor]
"""``obs``, ``actions`` (in [-1, 1]), ``rewards``, ``next_obs`` and ``terminated`` (1.0 where the episode
ended in a terminal state, so nothing is bootstrapped), each with the batch as leading dimension."""


@dataclass
class SACConfig:
    """SAC hyperparameters; defaults are cleanrl's except where massively parallel collection changes the
    trade-off (batch size, updates per environment step, critic layer norm), as noted."""

    gamma: float = 0.99  # discount
    tau: float = 0.005  # Polyak rate of the target Q networks
    batch_size: int = 4096  # transitions per update (cleanrl: 256; thousands of worlds make data cheap)
    buffer_size: int = 2_000_000  # replay capacity in transitions (cleanrl: 1M)
    learning_starts: int = 25_000  # env steps (all worlds) of uniform random actions before updates begin
    updates_per_iteration: int = 16  # gradient steps per vector-env step (cleanrl: 1 with one env)
    policy_lr: float = 3e-4  # Adam learning rate of the actor
    q_lr: float = 1e-3  # Adam learning rate of the Q networks and of log(alpha)
    actor_update_interval: int = 1  # update actor and alpha every k-th Q update (cleanrl's net rate is 1)
    hidden: tuple[int, ...] = (256, 256)  # widths of the actor and Q MLPs (ReLU)
    critic_layer_norm: bool = True  # LayerNorm after each hidden Q layer (stabilises large-batch, high-lr updates)
    autotune: bool = True  # tune alpha towards target_entropy (else alpha stays init_alpha)
    init_alpha: float = 1.0  # starting temperature (cleanrl's log_alpha = 0)
    target_entropy: float | None = None  # None: -act_dim
    capture: str = "auto"  # "auto": replay each update from a CUDA graph on CUDA; "none": always eager
    tf32: bool = True  # allow TF32 matmuls on CUDA

    def __post_init__(self) -> None:
        if isinstance(self.hidden, list):
            self.hidden = tuple(self.hidden)
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistent field."""
        checks = [
            (0.0 < self.gamma <= 1.0, "gamma must be in (0, 1]"),
            (0.0 < self.tau <= 1.0, "tau must be in (0, 1]"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.buffer_size >= 1, "buffer_size must be >= 1"),
            (self.learning_starts >= 0, "learning_starts must be >= 0"),
            (self.updates_per_iteration >= 0, "updates_per_iteration must be >= 0"),
            (self.policy_lr > 0 and self.q_lr > 0, "learning rates must be > 0"),
            (self.actor_update_interval >= 1, "actor_update_interval must be >= 1"),
            (len(self.hidden) >= 1 and all(int(h) >= 1 for h in self.hidden), "hidden needs widths >= 1"),
            (self.init_alpha > 0, "init_alpha must be > 0"),
            (self.capture in ("auto", "none"), "capture must be 'auto' or 'none'"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"invalid SACConfig: {message}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SACConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown SACConfig field(s) {sorted(unknown)}; known: {sorted(known)}")
        return cls(**dict(data))


class SquashedGaussianActor(nn.Module):
    """``a = tanh(mu(s) + sigma(s) * eps)``; ``members`` independent actors evaluated in one batched pass.

    Input ``(members, B, obs_dim)``, or ``(B, obs_dim)`` when ``members == 1``.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], members: int = 1) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden, self.members = obs_dim, act_dim, tuple(hidden), members
        self.net = EnsembleMLP(members, obs_dim, hidden, 2 * act_dim, activation="relu")

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log standard deviation of the pre-squash Gaussian."""
        flat = obs.dim() == 2
        out = self.net(obs.unsqueeze(0) if flat else obs)
        out = out.squeeze(0) if flat else out
        mean, raw = out.chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1.0)
        return mean, log_std

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample in (-1, 1) and its log-density (summed over action dimensions)."""
        mean, log_std = self(obs)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        pre = mean + log_std.exp() * noise
        gaussian = (-0.5 * noise.square() - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)
        # log(1 - tanh(u)^2) written so that it stays finite for large |u|
        squash = (2.0 * (math.log(2.0) - pre - F.softplus(-2.0 * pre))).sum(-1)
        return torch.tanh(pre), gaussian - squash

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action ``tanh(mu(s))``."""
        return torch.tanh(self(obs)[0])

    def spec(self) -> dict[str, Any]:
        """What rebuilds this actor: ``SquashedGaussianActor(**spec)``."""
        return {"obs_dim": self.obs_dim, "act_dim": self.act_dim, "hidden": list(self.hidden)}


def stack_actors(states: Sequence[Mapping[str, torch.Tensor]], spec: Mapping[str, Any],
                 device: str | torch.device = "cpu") -> SquashedGaussianActor:
    """One actor of ``len(states)`` members from single-member state dicts (for packed evaluation)."""
    if not states:
        raise ValueError("stack_actors needs at least one actor state")
    actor = SquashedGaussianActor(int(spec["obs_dim"]), int(spec["act_dim"]), tuple(spec["hidden"]),
                                  members=len(states))
    stacked = {key: torch.cat([s[key].to(torch.float32) for s in states], dim=0) for key in states[0]}
    actor.load_state_dict(stacked)
    return actor.to(device)


class _CriticMLP(nn.Module):
    """An ensemble of ReLU MLPs with optional per-member LayerNorm after each hidden layer."""

    def __init__(self, members: int, in_features: int, hidden: Sequence[int], layer_norm: bool) -> None:
        super().__init__()
        sizes = [in_features, *hidden, 1]
        self.layers = nn.ModuleList(EnsembleLinear(members, a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.norm_weight = nn.ParameterList(
            nn.Parameter(torch.ones(members, 1, h)) for h in hidden) if layer_norm else None
        self.norm_bias = nn.ParameterList(
            nn.Parameter(torch.zeros(members, 1, h)) for h in hidden) if layer_norm else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers[:-1]):
            x = layer(x)
            if self.norm_weight is not None:
                x = F.layer_norm(x, x.shape[-1:]) * self.norm_weight[i] + self.norm_bias[i]
            x = torch.relu(x)
        return self.layers[-1](x).squeeze(-1)


class TwinQ(nn.Module):
    """``Q_1, Q_2``: ``(B, obs_dim), (B, act_dim) -> (2, B)``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], layer_norm: bool) -> None:
        super().__init__()
        self.net = _CriticMLP(2, obs_dim + act_dim, hidden, layer_norm)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        x = torch.cat((obs, actions), dim=-1)
        return self.net(x.unsqueeze(0).expand(2, *x.shape))


class SACAgent(nn.Module):
    """The actor, the twin Q networks and their targets, ``log(alpha)``, and the update.

    Args:
        obs_dim / act_dim: flat observation and action sizes.
        config: hyperparameters.
    """

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.config = obs_dim, act_dim, config
        self.actor = SquashedGaussianActor(obs_dim, act_dim, config.hidden)
        self.critic = TwinQ(obs_dim, act_dim, config.hidden, config.critic_layer_norm)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(config.init_alpha)))
        self.target_entropy = float(-act_dim if config.target_entropy is None else config.target_entropy)
        self.optimizers: dict[str, torch.optim.Optimizer] = {}

    def make_optimizers(self, capturable: bool = False) -> None:
        """Adam for the actor, the Q networks and ``log(alpha)`` (cleanrl: alpha uses the Q learning rate)."""
        kwargs = {"capturable": True} if capturable else {}
        self.optimizers = {
            "actor": torch.optim.Adam(self.actor.parameters(), lr=self.config.policy_lr, **kwargs),
            "critic": torch.optim.Adam(self.critic.parameters(), lr=self.config.q_lr, **kwargs),
            "alpha": torch.optim.Adam([self.log_alpha], lr=self.config.q_lr, **kwargs),
        }

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False,
            generator: torch.Generator | None = None) -> torch.Tensor:
        """Actions in [-1, 1] for ``(B, obs_dim)`` observations: sampled, or ``tanh(mu)``."""
        return self.actor.mode(obs) if deterministic else self.actor.sample(obs, generator)[0]

    @torch.no_grad()
    def td_target(self, batch: Batch) -> torch.Tensor:
        """``r + gamma * (1 - terminated) * (min_i Q'_i(s', a') - alpha * log pi(a'|s'))``, ``a' ~ pi(s')``.

        Truncated transitions carry ``terminated = 0`` and the real final observation as ``next_obs``, so they
        bootstrap; terminal ones stop at the reward.
        """
        next_actions, next_log_prob = self.actor.sample(batch["next_obs"])
        next_q = self.critic_target(batch["next_obs"], next_actions).min(dim=0).values
        soft_value = next_q - self.alpha * next_log_prob
        return batch["rewards"] + self.config.gamma * (1.0 - batch["terminated"]) * soft_value

    def update(self, batch: Batch, update_actor: bool = True) -> dict[str, torch.Tensor]:
        """One SAC step on ``batch``: Q regression, then (if ``update_actor``) the actor and alpha, then the
        Polyak update of the targets. Returns detached 0-d metric tensors (no host synchronisation)."""
        opt = self.optimizers
        target = self.td_target(batch)
        q = self.critic(batch["obs"], batch["actions"])
        q_loss = F.mse_loss(q[0], target) + F.mse_loss(q[1], target)
        opt["critic"].zero_grad(set_to_none=True)
        q_loss.backward()
        opt["critic"].step()
        metrics = {"q_loss": q_loss.detach(), "q_mean": q.detach().mean()}

        if update_actor:
            actions, log_prob = self.actor.sample(batch["obs"])
            self.critic.requires_grad_(False)  # the actor loss differentiates through Q, not into it
            q_pi = self.critic(batch["obs"], actions).min(dim=0).values
            actor_loss = (self.alpha * log_prob - q_pi).mean()
            opt["actor"].zero_grad(set_to_none=True)
            actor_loss.backward()
            self.critic.requires_grad_(True)
            opt["actor"].step()
            metrics["actor_loss"] = actor_loss.detach()
            metrics["entropy"] = -log_prob.detach().mean()
            if self.config.autotune:
                alpha_loss = (-self.log_alpha.exp() * (log_prob.detach() + self.target_entropy)).mean()
                opt["alpha"].zero_grad(set_to_none=True)
                alpha_loss.backward()
                opt["alpha"].step()
                metrics["alpha_loss"] = alpha_loss.detach()
        metrics["alpha"] = self.alpha

        with torch.no_grad():
            target_params = list(self.critic_target.parameters())
            torch._foreach_lerp_(target_params, list(self.critic.parameters()), self.config.tau)
        return metrics


class GraphedUpdates:
    """Runs ``agent.update(sample(), update_actor)`` eagerly, or replayed from one CUDA graph per
    ``update_actor`` value. Every call is exactly one real update: the first ``warmup`` calls of each kind
    run eagerly on a side stream, the next one captures the graph and replays it.

    ``sample`` must be graph-safe (no host synchronisation, fixed output shapes: see
    :meth:`~yoeo_policies.online.replay.ReplayBuffer.sample`) and the optimisers capturable.
    """

    def __init__(self, agent: SACAgent, sample: Callable[[], Batch], capture: bool, warmup: int = 3) -> None:
        self.agent, self.sample, self.capture, self.warmup = agent, sample, capture, warmup
        self._graphs: dict[bool, torch.cuda.CUDAGraph] = {}
        self._outputs: dict[bool, dict[str, torch.Tensor]] = {}
        self._eager_calls = {True: 0, False: 0}

    def __call__(self, update_actor: bool) -> dict[str, torch.Tensor]:
        if not self.capture:
            return self.agent.update(self.sample(), update_actor)
        graph = self._graphs.get(update_actor)
        if graph is not None:
            graph.replay()
            return self._outputs[update_actor]
        if self._eager_calls[update_actor] < self.warmup:
            self._eager_calls[update_actor] += 1
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                out = self.agent.update(self.sample(), update_actor)
            torch.cuda.current_stream().wait_stream(side)
            return out
        graph = torch.cuda.CUDAGraph()
        try:
            with torch.cuda.graph(graph):
                self._outputs[update_actor] = self.agent.update(self.sample(), update_actor)
        except RuntimeError as error:  # capture is an optimisation: the eager update computes the same
            warnings.warn(f"CUDA graph capture of the SAC update failed ({error}); continuing with eager "
                          "updates", stacklevel=2)
            self.capture = False
            torch.cuda.synchronize()
            return self.agent.update(self.sample(), update_actor)
        self._graphs[update_actor] = graph
        graph.replay()
        return self._outputs[update_actor]
