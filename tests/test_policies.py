"""Gymnasium-ready policies and critic: round trips, input checks, action rescaling, dict observations, pi~."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch

from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.config import YOEOConfig
from yoeo_policies.data.adapters import adapter_for_space
from yoeo_policies.data.episodes import EpisodeDataset, from_arrays
from yoeo_policies.data.sources import load_d4rl_hdf5
from yoeo_policies.nn import ActionValueEnsemble
from yoeo_policies.policies import (
    ActorPolicy,
    Critic,
    DatasetError,
    NonParametricPolicy,
    UnverifiedDatasetWarning,
    policies_from_learner,
)

OBS_DIM, ACT_DIM = 6, 2
LOW, HIGH = np.array([-2.0, 0.0], np.float32), np.array([1.0, 5.0], np.float32)
ACTION_SPACE = gym.spaces.Box(LOW, HIGH, dtype=np.float32)
OBS_SPACE = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64)


def small_learner(obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM, seed: int = 0) -> YOEOLearner:
    config = YOEOConfig(seed=seed)
    config.value.hidden = config.action_value.hidden = config.actor.hidden = (16, 16)
    config.value.feature_dim, config.value.num_cosines = 8, 8
    config.value.ensemble_size, config.action_value.ensemble_size = 3, 3
    config.nonparametric.num_neighbours = 10
    torch.manual_seed(seed)
    return YOEOLearner(obs_dim, act_dim, config)


def toy_dataset(obs_dim: int = OBS_DIM, low: np.ndarray = LOW, high: np.ndarray = HIGH, episodes: int = 4,
                steps: int = 60, seed: int = 0, **kwargs) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    return from_arrays(
        [np.cumsum(rng.standard_normal((steps + 1, obs_dim)) * 0.3, axis=0) for _ in range(episodes)],
        [rng.uniform(low, high, (steps, len(low))).astype(np.float32) for _ in range(episodes)],
        [rng.standard_normal(steps) for _ in range(episodes)],
        [np.zeros(steps, bool) for _ in range(episodes)],
        [np.r_[np.zeros(steps - 1, bool), True] for _ in range(episodes)],
        **{"dataset_id": "toy-v0", "env_id": "Toy-v0", **kwargs},
    )


@pytest.fixture()
def trio() -> tuple[ActorPolicy, NonParametricPolicy, Critic, EpisodeDataset]:
    dataset = toy_dataset()
    return (*policies_from_learner(small_learner(), dataset, "Toy-v0", OBS_SPACE, ACTION_SPACE), dataset)


def observations(n: int, seed: int = 1, dim: int = OBS_DIM) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((n, dim))


def test_checkpoint_round_trip_gives_identical_actions_and_q(trio, tmp_path: Path) -> None:
    actor, nonparametric, critic, dataset = trio
    obs = observations(16)
    actions = actor.act(obs)
    directory = nonparametric.save_pretrained(tmp_path / "ckpt")
    actor2 = ActorPolicy.from_pretrained(directory)
    nonparametric2 = NonParametricPolicy.from_pretrained(directory, dataset=dataset)
    critic2 = Critic.from_pretrained(directory)
    np.testing.assert_array_equal(actor2.act(obs), actions)
    np.testing.assert_array_equal(nonparametric2.act(obs), nonparametric.act(obs))
    np.testing.assert_array_equal(critic2.q_values(obs, actions), critic.q_values(obs, actions))
    np.testing.assert_array_equal(critic2.value_quantiles(obs, [0.1, 0.5, 0.9]),
                                  critic.value_quantiles(obs, [0.1, 0.5, 0.9]))
    assert actor2.env_id == "Toy-v0" and actor2.action_space == ACTION_SPACE
    assert nonparametric2.dataset_record.sha256 == dataset.sha256()
    # every object writes the same checkpoint format
    np.testing.assert_array_equal(ActorPolicy.from_pretrained(actor2.save_pretrained(tmp_path / "again")).act(obs),
                                  actions)


@pytest.mark.parametrize("which", ["actor", "nonparametric"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_single_batched_and_torch_inputs_agree(which: str, dtype: type) -> None:
    dataset = toy_dataset()
    space = gym.spaces.Box(LOW.astype(dtype), HIGH.astype(dtype), dtype=dtype)
    actor, nonparametric, _ = policies_from_learner(small_learner(), dataset, "Toy-v0", OBS_SPACE, space)
    policy = actor if which == "actor" else nonparametric
    obs = observations(8)
    batch = policy.act(obs)
    assert isinstance(batch, np.ndarray) and batch.dtype == dtype and batch.shape == (8, ACT_DIM)
    assert np.all(batch >= space.low) and np.all(batch <= space.high)
    for i in range(8):
        single = policy(obs[i])
        assert single.dtype == dtype and single.shape == (ACT_DIM,)
        # BLAS kernels differ with the batch size, so the actor may differ in the last bit; pi~ picks the same action
        np.testing.assert_allclose(single, batch[i], rtol=0, atol=0 if which == "nonparametric" else 1e-6)
        assert policy(obs[i].astype(np.float32)).shape == (ACT_DIM,)
    torch_out = policy.act(torch.from_numpy(obs))
    assert isinstance(torch_out, torch.Tensor) and torch_out.dtype == torch.float32
    assert torch_out.device == torch.device("cpu") and torch_out.shape == (8, ACT_DIM)
    np.testing.assert_allclose(torch_out.numpy(), batch.astype(np.float32), rtol=0, atol=1e-6)
    assert bool((torch_out >= torch.from_numpy(LOW)).all() and (torch_out <= torch.from_numpy(HIGH)).all())
    action, state = policy.predict(obs, state="s", episode_start=np.ones(8, bool), deterministic=True)
    np.testing.assert_array_equal(action, batch)
    assert state == "s"
    np.testing.assert_allclose(policy.predict(obs[0])[0], batch[0], rtol=0, atol=1e-6)
    policy.reset()
    assert policy.to("cpu") is policy


def test_actor_and_critic_rescale_between_the_action_box_and_the_unit_box(trio) -> None:
    actor, _, critic, _ = trio
    learner = actor.learner
    obs = observations(5)
    obs_t = torch.from_numpy(obs).float()
    with torch.no_grad():
        unit = learner.actor(obs_t).numpy().astype(np.float64)
    expected = LOW + (unit + 1.0) / 2.0 * (HIGH - LOW)
    np.testing.assert_allclose(actor.act(obs), expected, rtol=0, atol=1e-6)
    env_actions = np.random.default_rng(2).uniform(LOW, HIGH, (5, ACT_DIM)).astype(np.float32)
    unit_actions = 2.0 * (env_actions - LOW) / (HIGH - LOW) - 1.0
    with torch.no_grad():
        want = learner.q.all_members(obs_t, torch.from_numpy(unit_actions).float()).numpy()
    np.testing.assert_allclose(critic.q_values(obs, env_actions), want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(critic.min_q(obs, env_actions), want.min(0), rtol=1e-6, atol=1e-6)


def test_critic_shapes_and_types(trio) -> None:
    _, _, critic, _ = trio
    obs, acts = observations(4), np.zeros((4, ACT_DIM), np.float32)
    assert critic.q_values(obs, acts).shape == (3, 4)
    assert critic.q_values(obs[0], acts[0]).shape == (3,)
    assert critic.min_q(obs, acts).shape == (4,) and critic.min_q(obs[0], acts[0]).shape == ()
    quantiles = critic.value_quantiles(obs, [0.1, 0.5])
    assert quantiles.shape == (3, 4, 2) and quantiles.dtype == np.float32
    assert critic.value_quantiles(obs[0], np.array([0.5])).shape == (3, 1)
    torch_q = critic.q_values(torch.from_numpy(obs).float(), torch.from_numpy(acts))
    assert isinstance(torch_q, torch.Tensor) and torch_q.shape == (3, 4)
    with pytest.raises(ValueError, match="taus"):
        critic.value_quantiles(obs, [0.5, 1.5])
    with pytest.raises(ValueError, match=r"actions have shape \(3, 2\), expected \(4, 2\)"):
        critic.q_values(obs, acts[:3])
    with pytest.raises(ValueError, match="NaN"):
        critic.q_values(obs, np.full((4, ACT_DIM), np.nan, np.float32))


BAD_OBSERVATIONS = {
    "short": (np.zeros(OBS_DIM - 1), r"shape \(5,\).*expected \(6,\)"),
    "batch short": (np.zeros((3, OBS_DIM - 1)), r"shape \(3, 5\)"),
    "3-d": (np.zeros((2, 3, OBS_DIM)), r"shape \(2, 3, 6\)"),
    "strings": (np.array(["a"] * OBS_DIM), r"dtype <U1.*floating-point"),
    "bool": (np.ones(OBS_DIM, bool), r"dtype bool"),
    "complex": (np.ones(OBS_DIM, np.complex64), r"dtype complex64"),
    "ints": (np.ones(OBS_DIM, np.int64), r"dtype int64.*float64"),
    "nan": (np.r_[np.zeros(OBS_DIM - 1), np.nan], r"NaN"),
    "inf": (np.r_[np.zeros(OBS_DIM - 1), np.inf], r"NaN or infinite"),
    "torch nan": (torch.full((2, OBS_DIM), float("nan")), r"NaN"),
    "torch bool": (torch.ones(OBS_DIM, dtype=torch.bool), r"dtype bool"),
    "dict": ({"observation": np.zeros(OBS_DIM)}, r"got a dict observation"),
}


@pytest.mark.parametrize("case", list(BAD_OBSERVATIONS))
def test_bad_observations_raise_value_error_before_any_network_runs(trio, case: str, monkeypatch) -> None:
    actor, nonparametric, critic, _ = trio

    def forbidden(*args, **kwargs):
        raise AssertionError("a network ran on an invalid observation")

    for module in (actor.learner.actor, actor.learner.q, actor.learner.value):
        monkeypatch.setattr(module, "forward", forbidden)
    monkeypatch.setattr(nonparametric.index, "search", forbidden)
    obs, message = BAD_OBSERVATIONS[case]
    for call in (actor.predict, nonparametric.predict, lambda o: critic.q_values(o, np.zeros(ACT_DIM))):
        with pytest.raises(ValueError, match=message):
            call(obs)


def test_single_and_batch_entry_points_refuse_the_other_kind(trio) -> None:
    actor, nonparametric, _, _ = trio
    for policy in (actor, nonparametric):
        with pytest.raises(ValueError, match="expected one observation.*use act"):
            policy(observations(2))
        with pytest.raises(ValueError, match="expected a batch"):
            policy.act(observations(1)[0])


def test_dict_observations_go_through_the_stored_adapter(tmp_path: Path) -> None:
    space = gym.spaces.Dict({
        "observation": gym.spaces.Box(-np.inf, np.inf, (3,), np.float64),
        "goal": gym.spaces.Dict({"b": gym.spaces.Box(-1, 1, (1,), np.float64),
                                 "a": gym.spaces.Box(-1, 1, (2,), np.float64)}),
    })
    adapter = adapter_for_space(space)
    assert adapter.flat_dim == 6
    dataset = toy_dataset(adapter=adapter.to_json())
    actor, nonparametric, critic = policies_from_learner(small_learner(), dataset, "Toy-v0", space, ACTION_SPACE)
    rng = np.random.default_rng(3)
    batch = {"observation": rng.standard_normal((4, 3)),
             "goal": {"a": rng.uniform(-1, 1, (4, 2)), "b": rng.uniform(-1, 1, (4, 1))}}
    single = {"observation": batch["observation"][0], "goal": {k: v[0] for k, v in batch["goal"].items()}}
    flat = adapter(batch)
    with torch.no_grad():
        unit = actor.learner.actor(torch.from_numpy(flat)).numpy().astype(np.float64)
    np.testing.assert_allclose(actor.act(batch), LOW + (unit + 1) / 2 * (HIGH - LOW), atol=1e-6)
    np.testing.assert_allclose(actor(single), actor.act(batch)[0], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(nonparametric(single), nonparametric.act(batch)[0])
    assert critic.q_values(single, np.zeros(ACT_DIM, np.float32)).shape == (3,)
    torch_batch = {"observation": torch.from_numpy(batch["observation"]),
                   "goal": {k: torch.from_numpy(v) for k, v in batch["goal"].items()}}
    assert isinstance(actor.act(torch_batch), torch.Tensor)

    with pytest.raises(ValueError, match="missing key 'goal/a'"):
        actor({"observation": single["observation"], "goal": {"b": single["goal"]["b"]}})
    with pytest.raises(ValueError, match="'goal/a' has shape \\(3,\\)"):
        actor({**single, "goal": {"a": np.zeros(3), "b": np.zeros(1)}})
    with pytest.raises(ValueError, match="leaf 'goal/b' has dtype <U1"):
        actor({**single, "goal": {"a": np.zeros(2), "b": np.array(["x"])}})
    with pytest.raises(ValueError, match="reads dict observations"):
        actor(flat[0])
    with pytest.raises(ValueError, match="NaN"):
        actor({**single, "observation": np.array([0.0, np.nan, 0.0])})

    directory = actor.save_pretrained(tmp_path / "dict")
    loaded = NonParametricPolicy.from_pretrained(directory, dataset=dataset)
    assert loaded.observation_space == space and loaded.adapter == adapter
    np.testing.assert_array_equal(loaded.act(batch), nonparametric.act(batch))


class HandSetQ(ActionValueEnsemble):
    """Two members: ``Q_e(s, a) = -|a - c_e s[:A]|^2 + b_e a_0``, so min-Q varies across the candidates."""

    coefficients = (0.5, -0.3)
    slopes = (0.2, 0.7)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        out = []
        for e, (c, b) in enumerate(zip(self.coefficients, self.slopes)):
            target = c * obs[e, ..., : actions.shape[-1]]
            out.append(-((actions[e] - target) ** 2).sum(-1) + b * actions[e, ..., 0])
        return torch.stack(out)

    @classmethod
    def numpy_min(cls, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        values = [-((actions - c * obs[..., : actions.shape[-1]]) ** 2).sum(-1) + b * actions[..., 0]
                  for c, b in zip(cls.coefficients, cls.slopes)]
        return np.min(values, axis=0)


@pytest.mark.parametrize("index", ["exact", "auto", "hnsw"])
def test_nonparametric_returns_the_max_min_q_action_of_the_k_nearest_states(index: str) -> None:
    dataset = toy_dataset(episodes=5, steps=60)
    learner = small_learner()
    learner.q = HandSetQ(OBS_DIM, ACT_DIM, ensemble_size=2)
    _, nonparametric, _ = policies_from_learner(learner, dataset, "Toy-v0", OBS_SPACE, ACTION_SPACE)
    nonparametric = NonParametricPolicy(learner, dataset, index=index, metadata=nonparametric.metadata)
    states, actions = dataset.state_action_pairs()
    queries = observations(12, seed=5) * 0.5 + states[::25][:12]
    got = nonparametric.act(queries)
    k = 10
    for query, action in zip(queries, got):
        distances = ((states.astype(np.float64) - query) ** 2).sum(1)
        nearest = np.argsort(distances)[:k]
        unit = 2.0 * (actions[nearest].astype(np.float64) - LOW) / (HIGH - LOW) - 1.0
        best = nearest[np.argmax(HandSetQ.numpy_min(np.broadcast_to(query, (k, OBS_DIM)), unit))]
        np.testing.assert_array_equal(action, actions[best])  # exactly the dataset action, bit for bit
    assert set(nonparametric.candidate_indices(torch.from_numpy(queries[:1]).float())[0].tolist()) == set(
        np.argsort(((states.astype(np.float64) - queries[0]) ** 2).sum(1))[:k].tolist())


def write_d4rl_file(path: Path, dataset: EpisodeDataset) -> None:
    """A D4RL-layout HDF5 file with next_observations, so load_d4rl_hdf5 gives back the same episodes."""
    eps = dataset.episodes
    with h5py.File(path, "w") as f:
        f["observations"] = np.concatenate([e.observations[:-1] for e in eps])
        f["next_observations"] = np.concatenate([e.observations[1:] for e in eps])
        f["actions"] = np.concatenate([e.actions for e in eps])
        f["rewards"] = np.concatenate([e.rewards for e in eps])
        f["terminals"] = np.concatenate([e.terminations for e in eps])
        f["timeouts"] = np.concatenate([e.truncations for e in eps])


def test_nonparametric_from_pretrained_finds_checks_or_asks_for_its_dataset(tmp_path: Path) -> None:
    write_d4rl_file(tmp_path / "toy.hdf5", toy_dataset())
    dataset = load_d4rl_hdf5(tmp_path / "toy.hdf5", env_id="Toy-v0", dataset_id="toy-v0")
    _, nonparametric, _ = policies_from_learner(small_learner(), dataset, "Toy-v0", OBS_SPACE, ACTION_SPACE)
    directory = nonparametric.save_pretrained(tmp_path / "ckpt")
    obs = observations(6)

    rebuilt = NonParametricPolicy.from_pretrained(directory)  # from the recorded file path
    np.testing.assert_array_equal(rebuilt.act(obs), nonparametric.act(obs))

    with pytest.raises(DatasetError, match=r"sha256 .* is not the one .* was trained on: 'toy-v0'"):
        NonParametricPolicy.from_pretrained(directory, dataset=toy_dataset(seed=9))

    (tmp_path / "toy.hdf5").unlink()
    with pytest.raises(DatasetError, match=r"dataset 'toy-v0' \(sha256 [0-9a-f]{64}, 240 transitions\).*does not "
                                           r"exist.*from_pretrained\(.*dataset=ds\)"):
        NonParametricPolicy.from_pretrained(directory)
    np.testing.assert_array_equal(NonParametricPolicy.from_pretrained(directory, dataset=dataset).act(obs),
                                  nonparametric.act(obs))


def test_verify_dataset_false_accepts_only_another_generation_of_the_same_dataset(tmp_path: Path) -> None:
    """A regeneration (same id and size, other values) is refused by default with the reason and the way out;
    verify_dataset=False takes it with a warning and records it; another id or size is refused even then."""
    trained_on, regenerated = toy_dataset(), toy_dataset(seed=9)
    assert (regenerated.num_transitions, regenerated.sha256() != trained_on.sha256()) == (
        trained_on.num_transitions, True)
    _, nonparametric, _ = policies_from_learner(small_learner(), trained_on, "Toy-v0", OBS_SPACE, ACTION_SPACE)
    directory = nonparametric.save_pretrained(tmp_path / "ckpt")
    with pytest.raises(DatasetError, match=r"reproducible bit for bit only .* verify_dataset=False"):
        NonParametricPolicy.from_pretrained(directory, dataset=regenerated)

    with pytest.warns(UnverifiedDatasetWarning, match="another generation of the same dataset"):
        policy = NonParametricPolicy.from_pretrained(directory, dataset=regenerated, verify_dataset=False)
    assert policy.candidate_dataset.sha256 == regenerated.sha256()
    assert policy.dataset_record.sha256 == trained_on.sha256()  # the training record is kept
    obs = observations(5)
    chosen = policy.select(torch.from_numpy(obs).float())
    np.testing.assert_array_equal(policy.act(obs), regenerated.state_action_pairs()[1][chosen.numpy()])
    assert NonParametricPolicy.from_pretrained(directory, dataset=trained_on).candidate_dataset is None

    for wrong in (toy_dataset(seed=9, dataset_id="toy-other-v0"), toy_dataset(seed=9, episodes=3)):
        with pytest.raises(DatasetError, match="accepts only another generation of the same dataset"):
            NonParametricPolicy.from_pretrained(directory, dataset=wrong, verify_dataset=False)


def test_nonparametric_from_pretrained_loads_a_local_minari_dataset(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    from yoeo_policies.data.sources import load_minari, write_minari_dataset

    write_minari_dataset(toy_dataset(), "yoeo/toy-v0", env_id=None)
    dataset = load_minari("yoeo/toy-v0")
    _, nonparametric, _ = policies_from_learner(small_learner(), dataset, "Toy-v0", OBS_SPACE, ACTION_SPACE)
    assert nonparametric.dataset_record.source["format"] == "minari"
    directory = nonparametric.save_pretrained(tmp_path / "ckpt")
    obs = observations(4)
    np.testing.assert_array_equal(NonParametricPolicy.from_pretrained(directory).act(obs), nonparametric.act(obs))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_policies_on_cuda_keep_torch_inputs_on_device_and_match_cpu(trio) -> None:
    actor, nonparametric, critic, dataset = trio
    obs = observations(32)
    cpu_actor, cpu_np = actor.act(obs), nonparametric.act(obs)
    nonparametric.to("cuda")  # moves the shared learner; the exact index is rebuilt on the GPU
    assert actor.device.type == "cuda" and type(nonparametric.index).__name__ == "ExactIndex"
    obs_cuda = torch.from_numpy(obs).cuda()
    out = nonparametric.act(obs_cuda)
    assert out.is_cuda and out.dtype == torch.float32
    np.testing.assert_array_equal(out.cpu().numpy(), cpu_np)
    np.testing.assert_array_equal(nonparametric.act(obs), cpu_np)  # NumPy in, NumPy out, from CUDA networks
    np.testing.assert_allclose(actor.act(obs_cuda).cpu().numpy(), cpu_actor, atol=1e-5)
    assert critic.q_values(obs_cuda, actor.act(obs_cuda)).is_cuda


def test_check_finite_false_skips_only_the_nan_check(trio) -> None:
    """The evaluation backends skip the NaN/inf check (a host wait for CUDA tensors); shape and dtype checks stay,
    and finite observations give the same actions either way."""
    actor, nonparametric, _, _ = trio
    obs = torch.from_numpy(observations(5)).float()
    for policy in (actor, nonparametric):
        torch.testing.assert_close(policy.act(obs, check_finite=False), policy.act(obs), rtol=0, atol=0)
        bad = obs.clone()
        bad[0, 0] = float("nan")
        with pytest.raises(ValueError, match="NaN"):
            policy.act(bad)
        assert policy.act(bad, check_finite=False).shape == (5, ACT_DIM)
        with pytest.raises(ValueError, match="expected"):
            policy.act(obs[:, :-1], check_finite=False)


def test_the_warp_backend_path_calls_policies_without_the_nan_check(trio) -> None:
    from evaluation.policy import PolicyAdapter

    actor = trio[0]
    calls: list[dict] = []

    class Recording:
        def act(self, obs, check_finite=True):
            calls.append({"check_finite": check_finite})
            return actor.act(obs, check_finite=check_finite)

    adapter = PolicyAdapter(Recording(), "rec")
    obs = torch.from_numpy(observations(3)).float()
    torch.testing.assert_close(adapter.act_torch(obs), actor.act(obs))
    adapter.act_numpy(obs.numpy())
    assert calls == [{"check_finite": False}, {"check_finite": True}]
    plain = PolicyAdapter(lambda o: torch.zeros(o.shape[0], ACT_DIM), "plain")  # no such keyword: called as is
    assert plain.act_torch(obs).shape == (3, ACT_DIM)
