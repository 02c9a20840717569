"""Collect whole episodes of a policy on a vector env, up to an exact number of transitions.

Episodes are numbered as they start and kept in that order; once the finished ones hold ``size`` transitions no
new episode starts, the running ones finish, and the first episodes (by number) up to ``size`` transitions are
returned, the last one cut if needed. So the data do not favour short episodes, and episode ``j`` always
starts from the reset seeded by ``(seed, j)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from tqdm.auto import tqdm

from ..data.episodes import Episode
from .envs import TorchVectorEnv, device_stream

Policy = Callable[[torch.Tensor], torch.Tensor]
"""``(n, obs_dim)`` observations -> ``(n, act_dim)`` actions in the env's units, on the env adapter's device."""


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed of episode ``episode`` of a run seeded ``seed`` (distinct runs do not share resets)."""
    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(1)[0])


@dataclass
class RolloutStats:
    """How the collected episodes ended."""

    episodes: int = 0
    transitions: int = 0
    terminated: int = 0
    truncated: int = 0
    cut: int = 0  # ended by the size (neither terminated nor truncated)
    dropped_nonfinite: int = 0  # episodes the simulator ended with a non-finite state (not kept)
    started: int = 0
    returns: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        r = np.asarray(self.returns, dtype=np.float64)
        return {"episodes": self.episodes, "transitions": self.transitions, "terminated_episodes": self.terminated,
                "truncated_episodes": self.truncated, "cut_episodes": self.cut,
                "dropped_nonfinite_episodes": self.dropped_nonfinite, "episodes_started": self.started,
                "mean_return": float(r.mean()) if r.size else None,
                "return_std": float(r.std()) if r.size else None}


def collect_episodes(env: TorchVectorEnv, policy: Policy, size: int, seed: int, progress: bool = False,
                     desc: str = "rollout") -> tuple[list[Episode], RolloutStats]:
    """Exactly ``size`` transitions of ``policy`` as whole episodes (the last possibly cut).

    ``env`` must wrap a vector env with ``AutoresetMode.DISABLED`` (as :func:`make_vector_env` builds them);
    episode ``j`` resets with :func:`episode_seed` ``(seed, j)``. Observations, actions and rewards are float32;
    terminations and truncations are as the env reported them (a time-limit end is a truncation); the cut
    episode, if any, has neither.
    """
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    if env.mode != AutoresetMode.DISABLED:
        raise ValueError(f"collect_episodes needs a vector env with autoreset disabled, got {env.mode}")
    env.auto_reset = False
    n = env.num_envs
    stats = RolloutStats()
    current = np.arange(n)  # episode each world runs; -1: idle (its steps are ignored)
    next_episode = n
    started_at = np.zeros(n, dtype=np.int64)  # step index where each world's current episode began
    rows: dict[int, np.ndarray] = {}  # step -> (n, width) host rows, kept while a running episode needs them
    oldest = 0
    finished: dict[int, tuple[Episode, bool, bool]] = {}
    finished_steps = 0
    d_o, d_a = env.obs_dim, env.act_dim
    bar = tqdm(total=size, desc=desc, unit="step", unit_scale=True, disable=not progress, dynamic_ncols=True,
               leave=False)
    with device_stream(env.env):
        obs = env.reset(seed=[episode_seed(seed, j) for j in range(n)])
        stats.started = n
        step_index = 0
        while (current >= 0).any():
            with torch.no_grad():
                actions = policy(obs)
            step = env.step(actions)
            host = torch.cat([obs, actions.to(torch.float32), step.reward[:, None], step.next_obs,
                              step.terminated[:, None].float(), step.truncated[:, None].float(),
                              step.valid[:, None].float()], dim=1).cpu().numpy()
            rows[step_index] = host
            ended = (host[:, -3] > 0.5) | (host[:, -2] > 0.5)
            seeds: list[int | None] = [None] * n
            for w in np.flatnonzero(ended & (current >= 0)):
                seg = np.stack([rows[s][w] for s in range(started_at[w], step_index + 1)])
                if (seg[:, -1] < 0.5).any():
                    stats.dropped_nonfinite += 1
                else:
                    observations = np.concatenate([seg[:, :d_o], seg[-1:, d_o + d_a + 1:2 * d_o + d_a + 1]])
                    term = bool(seg[-1, -3] > 0.5)
                    trunc = not term
                    flags_t, flags_u = np.zeros(len(seg), bool), np.zeros(len(seg), bool)
                    flags_t[-1], flags_u[-1] = term, trunc
                    finished[int(current[w])] = (Episode(observations, seg[:, d_o:d_o + d_a].copy(),
                                                         seg[:, d_o + d_a].copy(), flags_t, flags_u), term, trunc)
                    finished_steps += len(seg)
                    bar.update(min(finished_steps, size) - bar.n)
                if finished_steps < size:
                    current[w] = next_episode
                    seeds[w] = episode_seed(seed, next_episode)
                    next_episode += 1
                    stats.started += 1
                else:
                    current[w] = -1
            started_at[ended] = step_index + 1
            obs = env.reset(seed=seeds, mask=torch.as_tensor(ended, device=env.device)) if ended.any() else step.obs
            step_index += 1
            keep_from = int(started_at[current >= 0].min()) if (current >= 0).any() else step_index
            while oldest < keep_from:
                rows.pop(oldest, None)
                oldest += 1
    bar.close()

    episodes: list[Episode] = []
    total = 0
    for j in sorted(finished):
        episode, term, trunc = finished[j]
        left = size - total
        if left <= 0:
            break
        if len(episode) > left:
            episode = Episode(episode.observations[:left + 1], episode.actions[:left], episode.rewards[:left],
                              np.zeros(left, bool), np.zeros(left, bool))
            stats.cut += 1
        else:
            stats.terminated += int(term)
            stats.truncated += int(trunc)
        episodes.append(episode)
        stats.returns.append(float(episode.rewards.sum()))
        total += len(episode)
    stats.episodes, stats.transitions = len(episodes), total
    return episodes, stats
