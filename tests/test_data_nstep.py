"""n-step tables against hand-computed values, and the sampler's shapes, independence, seeding and coverage."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from yoeo_policies.data import Episode, EpisodeDataset, NStepSampler, build_nstep_tables

GAMMA = 0.5
N = 3


def episode(rewards: list[float], terminal: bool, truncated: bool, tag: int = 0) -> Episode:
    """Observations and actions encode (tag, t) so that gathered rows can be identified."""
    steps = len(rewards)
    obs = np.array([[tag * 100 + t, 1.0] for t in range(steps + 1)], dtype=np.float32)
    act = np.array([[tag * 100 + t] for t in range(steps)], dtype=np.float32)
    term = np.zeros(steps, bool)
    trunc = np.zeros(steps, bool)
    term[-1], trunc[-1] = terminal, truncated
    return Episode(obs, act, np.array(rewards), term, trunc)


def tables(*episodes: Episode, truncation: str = "bootstrap"):
    return build_nstep_tables(EpisodeDataset(list(episodes)), n=N, gamma=GAMMA, truncation=truncation)


# Rewards 1, 2, 3, 4 with gamma = 0.5 and n = 3:
#   t=0: 1 + 0.5*2 + 0.25*3 = 2.75 (3 steps)   t=1: 2 + 1.5 + 1 = 4.5 (3 steps, reaches the end)
#   t=2: 3 + 2 = 5 (2 steps)                    t=3: 4 (1 step)
# MC: G3 = 4, G2 = 5, G1 = 2 + 0.5*5 = 4.5, G0 = 1 + 0.5*4.5 = 3.25
REWARDS = [1.0, 2.0, 3.0, 4.0]
NSTEP = [2.75, 4.5, 5.0, 4.0]
STEPS = [3, 3, 2, 1]
MC = [3.25, 4.5, 5.0, 4.0]


@pytest.mark.parametrize("truncation", ["bootstrap", "drop"])
def test_terminal_episode(truncation: str) -> None:
    tab = tables(episode(REWARDS, terminal=True, truncated=False), truncation=truncation)
    np.testing.assert_allclose(tab.returns, NSTEP)
    np.testing.assert_array_equal(tab.steps, STEPS)
    np.testing.assert_allclose(tab.discounts, [0.125, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(tab.next_index, [3, 4, 4, 4])
    np.testing.assert_array_equal(tab.next_action_valid, [True, False, False, False])
    np.testing.assert_array_equal(tab.next_action_index, [3, 4, 4, 4])  # 4 = the zero row
    np.testing.assert_allclose(tab.mc_returns, MC)
    np.testing.assert_array_equal(tab.mc_truncated, [False] * 4)
    np.testing.assert_array_equal(tab.sample_index, [0, 1, 2, 3])  # terminal: every start, both modes


def test_truncated_episode_bootstrap() -> None:
    tab = tables(episode(REWARDS, terminal=False, truncated=True))
    np.testing.assert_allclose(tab.returns, NSTEP)
    np.testing.assert_allclose(tab.discounts, [0.125, 0.125, 0.25, 0.5])  # gamma^k, never 0
    np.testing.assert_array_equal(tab.next_index, [3, 4, 4, 4])  # bootstrap from the last observed state
    np.testing.assert_array_equal(tab.next_action_valid, [True, False, False, False])
    np.testing.assert_allclose(tab.mc_returns, MC)
    np.testing.assert_array_equal(tab.mc_truncated, [True] * 4)
    np.testing.assert_array_equal(tab.sample_index, [0, 1, 2, 3])


def test_truncated_episode_drop() -> None:
    tab = tables(episode(REWARDS, terminal=False, truncated=True), truncation="drop")
    np.testing.assert_array_equal(tab.sample_index, [0])  # only t + n < T has a_{t+n}
    assert tab.discounts[0] == pytest.approx(0.125) and tab.returns[0] == pytest.approx(2.75)


@pytest.mark.parametrize("truncated", [True, False])  # timeout, or unfinished (cut by the data)
def test_short_non_terminal_episode(truncated: bool) -> None:
    rewards = [1.0, 2.0]  # T = 2 < n = 3: t=0: 1 + 1 = 2 over 2 steps; t=1: 2 over 1 step
    tab = tables(episode(rewards, terminal=False, truncated=truncated))
    np.testing.assert_allclose(tab.returns, [2.0, 2.0])
    np.testing.assert_allclose(tab.discounts, [0.25, 0.5])
    np.testing.assert_array_equal(tab.next_index, [2, 2])
    np.testing.assert_allclose(tab.mc_returns, [2.0, 2.0])
    assert tables(episode(rewards, False, truncated), truncation="drop").sample_index.size == 0


@pytest.mark.parametrize("truncation", ["bootstrap", "drop"])
def test_short_terminal_episode(truncation: str) -> None:
    tab = tables(episode([1.0, 2.0], terminal=True, truncated=False), truncation=truncation)
    np.testing.assert_allclose(tab.returns, [2.0, 2.0])
    np.testing.assert_allclose(tab.discounts, [0.0, 0.0])
    np.testing.assert_array_equal(tab.sample_index, [0, 1])


def test_multi_episode_indices_and_long_mc() -> None:
    rng = np.random.default_rng(0)
    long_rewards = rng.normal(size=25).tolist()
    eps = [
        episode([1.0, 2.0], True, False, tag=0),
        episode(long_rewards, False, True, tag=1),
        episode(REWARDS, False, False, tag=2),
    ]
    tab = tables(*eps)
    # Observation rows: episode 0 -> 0..2, episode 1 -> 3..28, episode 2 -> 29..33.
    np.testing.assert_array_equal(tab.state_index[2:4], [3, 4])
    assert tab.next_index[2 + 24] == 28 and tab.next_index[-1] == 33
    np.testing.assert_array_equal(tab.episode_index, [0] * 2 + [1] * 25 + [2] * 4)
    expected_mc = [sum(GAMMA ** (j - t) * long_rewards[j] for j in range(t, 25)) for t in range(25)]
    np.testing.assert_allclose(tab.mc_returns[2:27], expected_mc, rtol=1e-12)
    expected_nstep = [sum(GAMMA**j * long_rewards[t + j] for j in range(min(N, 25 - t))) for t in range(25)]
    np.testing.assert_allclose(tab.returns[2:27], expected_nstep, rtol=1e-12)
    drop = tables(*eps, truncation="drop")
    np.testing.assert_array_equal(drop.sample_index, [0, 1, *range(2, 2 + 22), 27])


def test_default_n_and_gamma_match_the_paper() -> None:
    ds = EpisodeDataset([episode([1.0] * 12, True, False)])
    tab = build_nstep_tables(ds)
    assert tab.steps[0] == 10 and tab.discounts[0] == pytest.approx(0.99**10)
    assert tab.returns[0] == pytest.approx(sum(0.99**j for j in range(10)))


def make_sampler(truncation: str = "bootstrap") -> NStepSampler:
    eps = [episode(REWARDS, True, False, tag=0), episode([0.5] * 7, False, True, tag=1)]
    return NStepSampler(EpisodeDataset(eps), n=N, gamma=GAMMA, truncation=truncation)


def test_sample_shapes_and_consistency() -> None:
    sampler = make_sampler()
    assert sampler.size == sampler.num_states == 11
    batch = sampler.sample(64, 5, generator=torch.Generator().manual_seed(0))
    assert batch.observations.shape == (5, 64, 2) and batch.next_observations.shape == (5, 64, 2)
    assert batch.actions.shape == (5, 64, 1) and batch.next_actions.shape == (5, 64, 1)
    assert batch.returns.shape == batch.discounts.shape == batch.next_action_valid.shape == (5, 64)
    assert batch.observations.dtype == torch.float32 and batch.next_action_valid.dtype == torch.bool
    # Rows encode (tag, t): s_t's first entry equals a_t; s_{t+k} is k rows further on; a_{t+k} = a_t + k.
    steps = sampler.steps[batch.indices].to(torch.float32)
    torch.testing.assert_close(batch.observations[..., 0], batch.actions[..., 0])
    torch.testing.assert_close(batch.next_observations[..., 0], batch.observations[..., 0] + steps)
    valid = batch.next_action_valid
    torch.testing.assert_close(batch.next_actions[..., 0][valid], (batch.actions[..., 0] + steps)[valid])
    assert (batch.next_actions[~valid] == 0).all()
    torch.testing.assert_close(batch.returns, sampler.returns[batch.indices])


def test_members_get_independent_batches() -> None:
    sampler = make_sampler()
    idx = sampler.sample(2000, 4, generator=torch.Generator().manual_seed(1)).indices
    for a in range(4):
        for b in range(a + 1, 4):
            assert (idx[a] == idx[b]).float().mean() < 0.2  # 1/11 expected for independent draws
    counts = torch.bincount(idx.flatten(), minlength=sampler.size).float()
    assert counts.min() > 0.7 * counts.mean() and counts.max() < 1.3 * counts.mean()


def test_seeding_is_reproducible() -> None:
    sampler = make_sampler()
    first = sampler.sample(32, 3, generator=torch.Generator().manual_seed(7))
    again = sampler.sample(32, 3, generator=torch.Generator().manual_seed(7))
    other = sampler.sample(32, 3, generator=torch.Generator().manual_seed(8))
    assert torch.equal(first.indices, again.indices) and not torch.equal(first.indices, other.indices)
    torch.manual_seed(3)
    default_a = sampler.sample(32, 3).indices
    torch.manual_seed(3)
    assert torch.equal(default_a, sampler.sample(32, 3).indices)


@pytest.mark.parametrize("truncation", ["bootstrap", "drop"])
def test_every_sampleable_start_is_reached(truncation: str) -> None:
    sampler = make_sampler(truncation)
    expected = set(range(11)) if truncation == "bootstrap" else set(range(8))
    assert sampler.size == len(expected)
    seen = set(sampler.sample(500, 2, generator=torch.Generator().manual_seed(0)).indices.flatten().tolist())
    assert seen == expected


def test_sampler_rejects_bad_arguments() -> None:
    ds = EpisodeDataset([episode([1.0, 2.0], False, True)])
    with pytest.raises(ValueError, match="no n-step start states"):
        NStepSampler(ds, n=N, truncation="drop")
    with pytest.raises(ValueError, match="truncation must be one of"):
        NStepSampler(ds, truncation="cut")
    with pytest.raises(ValueError, match="positive int"):
        NStepSampler(ds, n=0)
    with pytest.raises(ValueError, match="gamma"):
        NStepSampler(ds, gamma=1.5)
    with pytest.raises(ValueError, match="batch_size"):
        NStepSampler(ds).sample(0, 2)


def test_float64_tables() -> None:
    sampler = NStepSampler(EpisodeDataset([episode(REWARDS, True, False)]), n=N, gamma=GAMMA, dtype=torch.float64)
    assert sampler.returns.dtype == torch.float64 and sampler.states.dtype == torch.float64
    torch.testing.assert_close(sampler.mc_returns, torch.tensor(MC, dtype=torch.float64))
    torch.testing.assert_close(sampler.next_observations[:, 0], torch.tensor([3.0, 4.0, 4.0, 4.0], dtype=torch.float64))


def random_episodes(seed: int = 0) -> EpisodeDataset:
    """Random observations, actions and rewards; terminal, truncated and unfinished episodes, some shorter than n."""
    rng = np.random.default_rng(seed)
    eps = []
    for i, length in enumerate([7, 2, 5, 1, 9, 4]):
        term, trunc = np.zeros(length, bool), np.zeros(length, bool)
        term[-1], trunc[-1] = i % 3 == 0, i % 3 == 1
        obs = rng.standard_normal((length + 1, 3)).astype(np.float32)
        act = rng.uniform(-1, 1, (length, 2)).astype(np.float32)
        eps.append(Episode(obs, act, rng.standard_normal(length), term, trunc))
    return EpisodeDataset(eps)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("truncation", ["bootstrap", "drop"])
def test_packed_gather_gives_the_fields_of_the_separate_tables(truncation: str, dtype: torch.dtype) -> None:
    sampler = NStepSampler(random_episodes(), n=N, gamma=GAMMA, truncation=truncation, dtype=dtype)
    torch.testing.assert_close(sampler.states, sampler.observations[sampler.state_index], rtol=0, atol=0)
    batch = sampler.sample(200, 3, generator=torch.Generator().manual_seed(0))
    idx = batch.indices
    assert idx.shape == (3, 200) and set(idx.flatten().tolist()) == set(sampler.sample_index.tolist())
    if truncation == "drop":
        assert sampler.size < sampler.num_states
    padded = torch.cat([sampler.actions, sampler.actions.new_zeros(1, sampler.actions.shape[1])])
    action_index = torch.as_tensor(build_nstep_tables(random_episodes(), N, GAMMA, truncation).next_action_index)
    expected = {
        "observations": sampler.states[idx],
        "actions": sampler.actions[idx],
        "returns": sampler.returns[idx],
        "discounts": sampler.discounts[idx],
        "next_observations": sampler.observations[sampler.next_index[idx]],
        "next_actions": padded[action_index[idx]],
        "next_action_valid": sampler.next_action_valid[idx],
    }
    for name, value in expected.items():
        got = getattr(batch, name)
        assert got.dtype == value.dtype and got.shape == value.shape, name
        assert torch.equal(got, value), name
    valid = batch.next_action_valid
    assert valid.any() and not valid.all()
    assert (batch.next_actions[~valid] == 0).all()
    assert torch.equal(sampler.gather(idx[0, :5]).returns, sampler.returns[idx[0, :5]])  # any index shape
