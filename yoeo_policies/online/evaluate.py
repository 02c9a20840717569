"""Evaluate many policy snapshots at once: ``K`` actors x ``E`` episodes in one vector env, one batched forward.

Episode ``i`` of every snapshot starts from the same reset (``reset(seed=seed + i)``), so snapshots are compared
on the same starts. Only each sub-env's first episode counts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from .envs import TorchVectorEnv, device_stream
from .sac import stack_actors

MakeEnv = Callable[[int], gym.vector.VectorEnv]
"""``make_env(num_envs)`` -> a vector env of that many sub-envs."""


@dataclass
class SnapshotReturns:
    """Per-snapshot returns of an evaluation: ``returns[k, i]`` is snapshot ``k``'s episode ``i``."""

    returns: np.ndarray
    lengths: np.ndarray
    seed: int
    stochastic: bool

    def summary(self, k: int) -> dict[str, Any]:
        """JSON of snapshot ``k``: mean/std return, mean length, episodes, seed, sampling."""
        r = self.returns[k]
        return {"return_mean": float(r.mean()), "return_std": float(r.std()),
                "length_mean": float(self.lengths[k].mean()), "episodes": int(r.size), "seed": self.seed,
                "sampling": "stochastic" if self.stochastic else "deterministic"}


def evaluate_actors(
    make_env: MakeEnv,
    actor_states: Sequence[Mapping[str, torch.Tensor]],
    actor_spec: Mapping[str, Any],
    episodes: int,
    seed: int,
    device: str | torch.device,
    stochastic: bool = True,
    max_steps: int = 100_000,
    progress: bool = False,
    desc: str = "evaluate",
) -> SnapshotReturns:
    """Run every actor for ``episodes`` episodes in one ``len(actor_states) * episodes``-wide vector env.

    Args:
        make_env: builds the vector env (any autoreset mode).
        actor_states: state dicts of single-member :class:`~yoeo_policies.online.sac.SquashedGaussianActor`.
        actor_spec: their ``spec()``.
        episodes: episodes per actor.
        seed: episode ``i`` resets with ``seed + i``; action noise comes from a generator seeded with ``seed``.
        device: where the actors run (and the env, for Warp).
        stochastic: sample actions (the data-collection policy) rather than take ``tanh(mu)``.
        max_steps: safety limit on vector steps.
    """
    k, e = len(actor_states), int(episodes)
    if k == 0:
        return SnapshotReturns(np.zeros((0, e)), np.zeros((0, e), dtype=np.int64), seed, stochastic)
    device = torch.device(device)
    actor = stack_actors(actor_states, actor_spec, device)
    env = TorchVectorEnv(make_env(k * e), device)
    generator = torch.Generator(device=device).manual_seed(int(seed))
    try:
        with device_stream(env.env):
            obs = env.reset(seed=[seed + (j % e) for j in range(k * e)])
            returns = torch.zeros(k * e, dtype=torch.float64, device=device)
            lengths = torch.zeros(k * e, dtype=torch.int64, device=device)
            running = torch.ones(k * e, dtype=torch.bool, device=device)
            bar = tqdm(total=k * e, desc=desc, unit="episode", disable=not progress, leave=False,
                       dynamic_ncols=True)
            steps = 0
            while bool(running.any()):
                if steps >= max_steps:
                    raise RuntimeError(f"evaluation did not finish within {max_steps} steps")
                with torch.no_grad():
                    batch = obs.view(k, e, -1)
                    act = actor.sample(batch, generator)[0] if stochastic else actor.mode(batch)
                step = env.step(env.scale_actions(act.reshape(k * e, -1)))
                counted = running & step.valid
                returns += torch.where(counted, step.reward.to(torch.float64), 0.0)
                lengths += counted.long()
                finished = running & (step.terminated | step.truncated)
                running &= ~finished
                obs = step.obs
                steps += 1
                bar.update(int(finished.sum()))
            bar.close()
    finally:
        env.close()
    return SnapshotReturns(returns.view(k, e).cpu().numpy(), lengths.view(k, e).cpu().numpy(), seed, stochastic)
