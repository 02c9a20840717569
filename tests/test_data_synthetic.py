"""Generated datasets: Hopper-v5 rollouts and the contextual bandit."""

from __future__ import annotations

import numpy as np
import pytest

from yoeo_policies.data import (
    NStepSampler,
    collect_hopper_dataset,
    contextual_bandit_best_action,
    contextual_bandit_dataset,
    contextual_bandit_reward,
)


def test_hopper_flags_budget_and_reproducibility() -> None:
    ds = collect_hopper_dataset(num_steps=400, seed=0)
    assert ds.num_transitions == 400 and ds.env_id == "Hopper-v5" and ds.obs_dim == 11 and ds.act_dim == 3
    assert all(ep.terminal for ep in ds.episodes[:-1])  # noisy episodes that end before 1000 steps fall
    last = ds.episodes[-1]
    assert not last.terminations.any() and not last.truncations.any()  # cut by the budget: unfinished
    assert len(ds.metadata["noise_levels"]) == len(ds)
    assert collect_hopper_dataset(num_steps=400, seed=0).sha256() == ds.sha256()
    assert collect_hopper_dataset(num_steps=400, seed=1).sha256() != ds.sha256()
    NStepSampler(ds)  # a valid sampler input


def test_hopper_truncation_is_reported() -> None:
    ds = collect_hopper_dataset(num_steps=1005, seed=0, noise_range=(0.0, 0.0))
    first = ds.episodes[0]
    assert len(first) == 1000 and first.truncations[-1] and not first.terminal  # the TimeLimit
    assert len(ds.episodes[1]) == 5


def test_scripted_policy_beats_random() -> None:
    def mean_finished_return(policy: str) -> float:
        ds = collect_hopper_dataset(num_steps=1500, seed=0, policy=policy)
        finished = [ep for ep in ds if ep.terminal or ep.truncations[-1]]
        return float(np.mean([ep.rewards.sum() for ep in finished]))

    assert mean_finished_return("noisy-scripted") > 2 * mean_finished_return("random")
    with pytest.raises(ValueError, match="policy must be one of"):
        collect_hopper_dataset(num_steps=10, policy="expert")


def test_contextual_bandit() -> None:
    ds = contextual_bandit_dataset(num_samples=600, seed=0)
    assert len(ds) == 600 and ds.obs_dim == 2 and ds.act_dim == 1
    assert all(len(ep) == 1 and ep.terminal for ep in ds)
    states, actions = ds.state_action_pairs()
    best = contextual_bandit_best_action(states)
    np.testing.assert_allclose(best[:, 0], np.where(states[:, 0] >= 0, 0.8, -0.8))
    rewards = np.array([ep.rewards[0] for ep in ds])
    np.testing.assert_allclose(rewards, contextual_bandit_reward(states, actions))
    near_best = np.abs(actions - best)[:, 0] < 0.2
    assert near_best.mean() == pytest.approx(1 / 3, abs=0.06)  # the best cluster is in the data's support
    assert rewards[near_best].min() > 0.6
    bc_action = np.full_like(actions, actions.mean())  # behaviour cloning's mean action
    assert contextual_bandit_reward(states, bc_action).mean() < 0.05
    sampler = NStepSampler(ds)
    assert float(sampler.discounts.abs().max()) == 0.0
