"""``evaluate_many(on_progress=...)``: per-policy episode counts on both backends, and stopping from the callback."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from evaluation import evaluate_many


class Linear:
    def __init__(self, seed: int) -> None:
        self.weight = 0.3 * torch.randn(11, 3, generator=torch.Generator().manual_seed(seed))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (11,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)

    def act(self, obs):
        if isinstance(obs, np.ndarray):
            return np.tanh(obs.astype(np.float32) @ self.weight.numpy())
        return torch.tanh(obs.to(torch.float32) @ self.weight.to(obs.device))


class Stop(Exception):
    pass


BACKENDS = {"gymnasium": {"vectorization": "sync", "num_envs": 2}, "warp": {"device": "cpu"}}


@pytest.mark.parametrize("backend", list(BACKENDS))
def test_progress_counts_each_policys_finished_episodes(backend: str) -> None:
    seen: list[list[int]] = []
    policies = {"a": Linear(0), "b": Linear(1)}
    results = evaluate_many(policies, "hopper", episodes=3, backend=backend, seed=2, max_episode_steps=40,
                            progress=False, on_progress=lambda done: seen.append(list(done)), **BACKENDS[backend])
    assert seen[-1] == [3, 3]
    assert all(len(s) == 2 and 0 <= min(s) and max(s) <= 3 for s in seen)
    assert all(all(x <= y for x, y in zip(s, t)) for s, t in zip(seen, seen[1:]))  # never goes back
    assert any(0 < sum(s) < 6 for s in seen)  # reported during the run, not only at the end
    without = evaluate_many(policies, "hopper", episodes=3, backend=backend, seed=2, max_episode_steps=40,
                            progress=False, **BACKENDS[backend])
    assert [r.episode_return for r in results[1].records] == [r.episode_return for r in without[1].records]


@pytest.mark.parametrize("backend", list(BACKENDS))
def test_an_exception_from_the_callback_stops_the_evaluation(backend: str) -> None:
    calls = []

    def stop_after_three(done: list[int]) -> None:
        calls.append(done)
        if len(calls) == 3:
            raise Stop

    with pytest.raises(Stop):
        evaluate_many([Linear(0)], "hopper", episodes=2, backend=backend, seed=0, max_episode_steps=500,
                      progress=False, on_progress=stop_after_three, **BACKENDS[backend])
    assert len(calls) == 3
