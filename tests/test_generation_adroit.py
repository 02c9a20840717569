"""Adroit recipes on tiny sizes (CPU): expert rollouts, the door human replay, door cloned, and the refusals.

Tests that read the DAPG policies or demonstrations skip, saying why, when ``../shared/data/dapg`` (or
``$YOEO_DAPG_DIR``) is absent.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from yoeo_policies.data import Episode, load_minari
from yoeo_policies.generation import RecipeNotAvailableError, find_manifest, generate_dataset, load_generated
from yoeo_policies.generation.adroit import (
    ADROIT_ENV_IDS,
    DAPG_DIR_ENV,
    DapgDataMissingError,
    GaussianMLPPolicy,
    RolloutSettings,
    _reset_seed,
    dapg_dir,
    dapg_file,
    generate_cloned,
    generate_expert,
    generate_human,
    load_demonstrations,
    mix_cloned,
    rollout_policy,
)


def _dapg_available() -> bool:
    try:
        dapg_dir()
    except DapgDataMissingError:
        return False
    return True


needs_dapg = pytest.mark.skipif(
    not _dapg_available(),
    reason=f"DAPG policies/demonstrations not found: set {DAPG_DIR_ENV} or provide ../shared/data/dapg",
)


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def _tiny(dataset_id: str):
    return find_manifest(dataset_id).tiny_manifest()


# --------------------------------------------------------------------------------------------------- no data needed


def test_missing_dapg_data_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv(DAPG_DIR_ENV, str(tmp_path))
    message = f"door-expert-policy.npz is missing from {tmp_path}.*{DAPG_DIR_ENV}"
    with pytest.raises(DapgDataMissingError, match=message):
        dapg_file("door-expert-policy.npz")
    with pytest.raises(DapgDataMissingError, match="door-expert-policy.npz"):
        generate_expert(_tiny("yoeo-gen/door/expert-v0"), size=None, seed=0, device="cpu", progress=False,
                        work_dir=tmp_path)
    monkeypatch.setenv(DAPG_DIR_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(DapgDataMissingError, match="is not a directory"):
        dapg_dir()


@pytest.mark.parametrize("task", ["pen", "hammer", "relocate"])
@pytest.mark.parametrize("kind", ["human", "cloned"])
def test_no_human_data_means_no_dataset(task, kind, tmp_path):
    manifest = find_manifest(f"yoeo-gen/{task}/{kind}-v0")
    assert not manifest.available and "no human demonstrations" in manifest.unavailable_reason
    recipe = generate_human if kind == "human" else generate_cloned
    with pytest.raises(RecipeNotAvailableError, match="not available: no human demonstrations in this project"):
        recipe(manifest, size=100, seed=0, device="cpu", progress=False, work_dir=tmp_path)
    with pytest.raises(RecipeNotAvailableError, match="no human demonstrations"):
        generate_dataset(manifest, size=100, work_dir=tmp_path)


def _episode(steps: int, value: float, truncated: bool = True) -> Episode:
    trunc = np.zeros(steps, bool)
    trunc[-1] = truncated
    return Episode(np.full((steps + 1, 2), value), np.zeros((steps, 1)), np.full(steps, value),
                   np.zeros(steps, bool), trunc)


def test_cloned_mixture_follows_hand_dapg_combined():
    cloned = [_episode(10, 1.0) for _ in range(5)]
    demos = [_episode(7, 2.0), _episode(5, 3.0)]
    mixed, stats = mix_cloned(cloned, demos, 50)
    assert [len(ep) for ep in mixed] == [10, 10, 10, 7, 5, 7, 1]
    assert [float(ep.rewards[0]) for ep in mixed] == [1, 1, 1, 2, 3, 2, 3]
    assert bool(mixed[4].truncations[-1]) and not mixed[-1].truncations[-1] and not mixed[-1].terminations[-1]
    assert stats["cloned_transitions"] == 30 and stats["demonstration_transitions"] == 20
    mixed, _ = mix_cloned([_episode(100, 1.0)], demos, 60)
    assert [len(ep) for ep in mixed] == [30, 7, 5, 7, 5, 6]
    assert sum(len(ep) for ep in mixed) == 60 and not mixed[0].truncations[-1]


# --------------------------------------------------------------------------------------------------- expert


@needs_dapg
def test_dapg_expert_mean_action_opens_the_door():
    policy = GaussianMLPPolicy.from_npz(dapg_file("door-expert-policy.npz"))
    assert (policy.obs_dim, policy.act_dim, policy.hidden_sizes) == (39, 28, (32, 32))
    obs = np.random.default_rng(0).normal(size=(4, 39))
    noise = np.random.default_rng(1).normal(size=(4, 28))
    assert np.allclose(policy.sample(obs, noise) - policy.mean(obs), np.exp(policy.log_std) * noise)
    episodes, stats = rollout_policy("AdroitHandDoor-v1", policy, transitions=200, episode_steps=200, seed=0,
                                     sample=False, settings=RolloutSettings(1, "sync"), progress=False)
    assert stats["success_rate"] == 1.0
    assert episodes[0].rewards.sum() > 2000  # the README measured 3011 on average with mean actions


@needs_dapg
@pytest.mark.parametrize("task", sorted(ADROIT_ENV_IDS))
def test_tiny_expert_rollouts(task, tmp_path):
    manifest = _tiny(f"yoeo-gen/{task}/expert-v0")
    steps = manifest.params["episode_steps"]
    assert steps == (100 if task == "pen" else 200)
    data = generate_expert(manifest, size=None, seed=5, device="cpu", progress=False, work_dir=tmp_path)
    assert data.env_id == ADROIT_ENV_IDS[task] and data.num_transitions == manifest.target_transitions
    assert [len(ep) for ep in data] == [steps, steps, steps // 4]
    assert [bool(ep.truncations[-1]) for ep in data] == [True, True, False]
    assert not any(ep.terminations.any() for ep in data)
    assert all(np.abs(ep.actions).max() <= 1.0 for ep in data)
    full = [float(ep.rewards.sum()) for ep in data[:2]]
    assert manifest.reference_score().normalise(np.mean(full)) > 25  # a broken policy scores about 0

    # The recorded transitions are what the env does: replay episode 1 from its reset seed.
    from evaluation.tasks import get_task

    env = get_task(ADROIT_ENV_IDS[task]).make_env(max_episode_steps=steps)
    ep = data[1]
    obs, _ = env.reset(seed=_reset_seed(5, 1, 0))
    assert np.array_equal(np.float32(obs), ep.observations[0])
    for t in range(len(ep)):
        obs, reward, _, truncated, _ = env.step(ep.actions[t])
        assert reward == ep.rewards[t] and np.array_equal(np.float32(obs), ep.observations[t + 1])
    assert truncated
    env.close()


@needs_dapg
def test_expert_data_do_not_depend_on_batching(tmp_path):
    manifest = _tiny("yoeo-gen/door/expert-v0")
    runs = {}
    for num_envs, seed in ((1, 1), (3, 1), (3, 2)):
        params = {**manifest.params, "num_envs": num_envs, "vectorization": "sync"}
        batched = dataclasses.replace(manifest, params=params)
        runs[num_envs, seed] = generate_expert(batched, size=450, seed=seed, device="cpu", progress=False,
                                               work_dir=tmp_path)
    assert runs[1, 1].metadata["rollouts"]["num_envs"] == 1 and runs[3, 1].metadata["rollouts"]["num_envs"] == 3
    assert runs[1, 1].sha256() == runs[3, 1].sha256()
    assert runs[3, 2].sha256() != runs[3, 1].sha256()


# --------------------------------------------------------------------------------------------------- human, cloned


@needs_dapg
def test_tiny_door_human_replays_from_the_recorded_start_states(tmp_path):
    demos = load_demonstrations(dapg_file("door-human-demos.npz"))
    assert len(demos) == 25 and sum(len(d) for d in demos) == 6729
    data = generate_human(_tiny("yoeo-gen/door/human-v0"), size=None, seed=0, device="cpu", progress=False,
                          work_dir=tmp_path)
    assert [len(ep) for ep in data] == [len(demos[0]), 400 - len(demos[0])]
    assert bool(data[0].truncations[-1]) and not data[1].truncations[-1] and not data[1].terminations[-1]
    assert np.array_equal(data[0].actions, np.clip(demos[0].actions, -1, 1).astype(np.float32))
    # Handle position (obs 32:35) at the start follows each demonstration's recorded door position.
    moved = data[1].observations[0, 32:35] - data[0].observations[0, 32:35]
    recorded = demos[1].init_state["door_body_pos"] - demos[0].init_state["door_body_pos"]
    assert np.allclose(moved, recorded, atol=1e-6)
    replay = data.metadata["replay"]
    assert replay["demonstrations_replayed"] == 2 and len(replay["max_obs_deviation_per_dim"]) == 39
    assert 0 < replay["max_obs_deviation_at_start"] <= replay["max_obs_deviation"] < 5
    with pytest.raises(ValueError, match="6729 transitions"):
        generate_human(_tiny("yoeo-gen/door/human-v0"), size=7000, seed=0, device="cpu", progress=False,
                       work_dir=tmp_path)


@needs_dapg
def test_tiny_door_cloned_mixes_rollouts_and_demonstrations(tmp_path):
    manifest = _tiny("yoeo-gen/door/cloned-v0")
    assert manifest.params["bc"]["steps"] == 200 and manifest.params["bc"]["batch_size"] == 256
    data = generate_cloned(manifest, size=None, seed=0, device="cpu", progress=False, work_dir=tmp_path)
    human = generate_human(_tiny("yoeo-gen/door/human-v0"), size=400, seed=0, device="cpu", progress=False,
                           work_dir=tmp_path)
    assert [len(ep) for ep in data] == [200, 200, len(human[0]), len(human[1])]
    assert all(bool(ep.truncations[-1]) for ep in data[:3]) and not data[3].truncations[-1]
    for mixed, demo in zip(data.episodes[2:], human):
        assert np.array_equal(mixed.observations, demo.observations) and np.array_equal(mixed.actions, demo.actions)
    assert not np.array_equal(data[0].actions[:len(human[0])], human[0].actions[:200])
    meta = data.metadata
    assert meta["mixture"]["cloned_transitions"] == 400 and meta["mixture"]["demonstration_transitions"] == 400
    assert meta["behaviour_cloning"]["final_mse"] < meta["behaviour_cloning"]["initial_mse"]
    saved = GaussianMLPPolicy.from_npz(tmp_path / "bc_policy.npz")
    assert saved.hidden_sizes == (64, 64) and saved.activation == "relu"
    obs = data[0].observations[:5].astype(np.float64)
    assert np.allclose(saved.mean(obs), np.clip(saved.mean(obs), -10, 10)) and saved.mean(obs).shape == (5, 28)
    assert (tmp_path / "bc_policy.json").is_file()


@needs_dapg
def test_door_human_end_to_end_through_minari(tmp_path, minari_root):
    tiny = _tiny("yoeo-gen/door/human-v0")
    result = generate_dataset(tiny, work_dir=tmp_path, progress=False)
    assert result.manifest_written is None
    data = load_generated(tiny.dataset_id)
    assert data.sha256() == result.record.sha256 and data.env_id == "AdroitHandDoor-v1"
    loaded = load_minari(tiny.dataset_id)
    assert [bool(ep.truncations[-1]) for ep in loaded] == [True, False]
    assert not any(ep.terminations.any() for ep in loaded)
    stats = result.record.recipe_stats
    assert stats["demos_source"]["file"] == "door-human-demos.npz" and len(stats["demos_source"]["sha256"]) == 64
    assert stats["replay"]["max_obs_deviation"] > 0
    returns = [float(ep.rewards.sum()) for ep in loaded][:1]  # the second episode is cut by the size
    assert result.record.normalised_score == pytest.approx(tiny.reference_score().normalise(np.mean(returns)))
