"""The locomotion recipes at tiny size on a tiny SAC run: sizes, episode ends, sampling, provenance, medium-replay
cut at the medium snapshot, medium-expert = medium + expert, and the missing-run error."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from yoeo_policies.generation import find_manifest
from yoeo_policies.generation import locomotion as L
from yoeo_policies.online import OnlineTrainConfig, load_behaviour, sac_run_dir, train_online
from yoeo_policies.online.behaviour import MediumReplayMissingError

EPISODE_STEPS = 40


def _sac_overrides() -> dict:
    return {"num_envs": 2, "total_env_steps": 300, "backend": "gymnasium", "snapshot_interval": 100,
            "eval_episodes": 1, "final_eval_episodes": 2, "final_eval_candidates": 2, "archive_envs": 2,
            "sac": {"batch_size": 32, "buffer_size": 1000, "learning_starts": 100, "updates_per_iteration": 1,
                    "hidden": [32, 32]}}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A generation work dir whose family directory holds the tiny SAC run at the default place."""
    root = tmp_path_factory.mktemp("generation") / "locomotion"
    overrides = _sac_overrides()
    config = OnlineTrainConfig.from_dict({**OnlineTrainConfig(env_id="Hopper-v5").to_dict(), **overrides})
    train_online(config, sac_run_dir(root, "Hopper-v5", 0), device="cpu", progress=False)
    work_dir = root / "hopper-dataset-v0"
    work_dir.mkdir()
    return work_dir


def manifest(kind: str, **params):
    base = find_manifest(f"yoeo-gen/hopper/{kind}-v0").tiny_manifest()
    return dataclasses.replace(base, params={"episode_steps": EPISODE_STEPS, "num_envs": 3, **params})


def generate(kind: str, work_dir, size: int, seed: int = 0, **params):
    recipe = getattr(L, "generate_" + kind.replace("-", "_"))
    return recipe(manifest(kind, **params), size=size, seed=seed, device="cpu", progress=False, work_dir=work_dir)


def healthy(obs: np.ndarray) -> bool:
    """Hopper-v5's health test on an observation (height obs[0], angle obs[1])."""
    return bool(obs[0] > 0.7 and abs(obs[1]) < 0.2 and (np.abs(obs[1:]) < 100).all())


def check_episode_ends(data, size: int, episode_steps: int = EPISODE_STEPS) -> None:
    assert data.num_transitions == size and data.env_id == "Hopper-v5"
    ends = [(bool(e.terminations[-1]), bool(e.truncations[-1])) for e in data]
    for i, (episode, (term, trunc)) in enumerate(zip(data, ends)):
        assert not (term and trunc)
        final = episode.observations[-1]
        if term:
            assert not healthy(final), "a terminal episode must end in an unhealthy state"
        elif trunc:
            assert len(episode) == episode_steps and healthy(final), "truncation = the time limit"
        else:
            assert i == len(data) - 1, "only the episode cut by the size is unfinished"
        assert all(healthy(o) for o in episode.observations[:-1])
        assert episode.observations.dtype == np.float32
    assert any(t for t, _ in ends) and any(u for _, u in ends)


def test_random_is_exact_size_with_correct_episode_ends_and_seeded(work):
    data = generate("random", work, 700)
    check_episode_ends(data, 700)
    assert data.metadata["recipe"] == "locomotion.random" and data.metadata["seeds"]["generation"] == 0
    assert data.ref_max_score == 3234.3
    assert generate("random", work, 700).sha256() == data.sha256()
    assert generate("random", work, 700, seed=1).sha256() != data.sha256()
    actions = np.concatenate([e.actions for e in data])
    assert actions.min() < -0.9 and actions.max() > 0.9 and abs(actions.mean()) < 0.1


@pytest.mark.parametrize("role", ["medium", "expert"])
def test_policy_datasets_sample_the_chosen_snapshot_and_record_it(work, role):
    data = generate(role, work, 500)
    check_episode_ends(data, 500)
    behaviour = load_behaviour(work.parent / "sac" / "Hopper-v5-seed0")
    chosen = behaviour.meta["selection"][role]
    recorded = data.metadata["behaviour_policy"]
    assert recorded["env_steps"] == chosen["env_steps"] and recorded["snapshot_sha256"] == chosen["sha256"]
    assert recorded["evaluated_return"] == chosen["final_evaluation"]["return_mean"]
    assert recorded["expert_return"] == behaviour.meta["selection"]["expert"]["final_evaluation"]["return_mean"]
    assert data.metadata["seeds"] == {**data.metadata["seeds"], "generation": 0, "sac": 0}
    assert data.metadata["behaviour_run"]["directory"].endswith("Hopper-v5-seed0")
    actor = behaviour.actor(role)
    obs = torch.as_tensor(np.concatenate([e.observations[:-1] for e in data]))
    actions = torch.as_tensor(np.concatenate([e.actions for e in data]))
    with torch.no_grad():
        gap = (actions - actor.mode(obs)).abs().mean(dim=1)
    assert (gap > 1e-4).float().mean() > 0.95  # sampled from the policy, not its mean
    assert generate(role, work, 500, seed=3).sha256() != data.sha256()


def test_medium_expert_is_medium_then_expert(work):
    data = generate("medium-expert", work, 401)
    medium, expert = generate("medium", work, 200), generate("expert", work, 201)
    assert data.num_transitions == 401 and len(data) == len(medium) + len(expert)
    for got, want in zip(data, [*medium, *expert]):
        assert np.array_equal(got.observations, want.observations) and np.array_equal(got.actions, want.actions)
    assert data.metadata["transitions"] == {"medium": 200, "expert": 201}


def test_medium_replay_is_the_training_data_up_to_the_medium_snapshot(work):
    behaviour = load_behaviour(work.parent / "sac" / "Hopper-v5-seed0")
    medium_iteration = behaviour.meta["selection"]["medium"]["iteration"]
    data = generate("medium-replay", work, 10_000)
    stats = data.metadata["data"]
    assert data.num_transitions == 2 * medium_iteration == stats["transitions"]  # both archived worlds, all of it
    assert stats["medium_iteration"] == medium_iteration and stats["worlds"] == [0, 1]
    assert data.metadata["behaviour_policy"]["env_steps"] == behaviour.meta["selection"]["medium"]["env_steps"]
    archived = behaviour.medium_replay()
    assert [i["start_iteration"] for _, i in archived] == sorted(i["start_iteration"] for _, i in archived)
    for episode, info in archived:
        assert info["start_iteration"] + len(episode) <= medium_iteration
        if info["cut"]:  # still running at the medium snapshot
            assert info["start_iteration"] + len(episode) == medium_iteration
            assert not episode.terminations[-1] and not episode.truncations[-1]
        else:
            assert episode.terminations[-1] != healthy(episode.observations[-1])
    assert stats["unfinished_episodes"] == sum(i["cut"] for _, i in archived) >= 1
    smaller = generate("medium-replay", work, medium_iteration)
    assert smaller.metadata["data"]["worlds"] == [0] and smaller.num_transitions == medium_iteration
    torn = generate("medium-replay", work, 7)
    assert torn.num_transitions == 7


def test_missing_run_is_an_error_naming_the_command_unless_training_is_allowed(tmp_path, monkeypatch):
    monkeypatch.setattr(L, "SHIPPED_BEHAVIOUR_DIR", tmp_path / "nothing-shipped")
    work = tmp_path / "locomotion" / "walker-v0"
    work.mkdir(parents=True)
    with pytest.raises(L.BehaviourRunMissingError, match="yoeo online-train --env Hopper-v5 --out"):
        generate("expert", work, 50)
    assert not (tmp_path / "locomotion" / "sac").exists()
    overrides = {**_sac_overrides(), "total_env_steps": 200}
    data = generate("expert", work, 50, train_if_missing=True, sac=overrides)
    run = data.metadata["behaviour_run"]
    assert run["trained_by_this_generation"] and run["env_steps"] == 200
    assert run["directory"].startswith(str(tmp_path / "locomotion" / "sac" / "Hopper-v5-seed0-"))  # hashed name
    assert not (tmp_path / "locomotion" / "sac" / "Hopper-v5-seed0").exists()


def test_random_on_mujoco_warp_records_the_same_kind_of_episodes(work):
    data = generate("random", work, 150, backend="warp", num_envs=2, episode_steps=18)
    check_episode_ends(data, 150, episode_steps=18)
    assert data.metadata["rollout"]["backend"] == "warp"


def test_generate_dataset_writes_medium_replay_and_medium_as_minari_datasets(work, tmp_path, monkeypatch):
    from yoeo_policies.generation import generate_dataset, load_generated

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    for kind, size in (("medium-replay", 10_000), ("medium", 300)):
        result = generate_dataset(manifest(kind), size=size, work_dir=work, progress=False)
        record = result.record
        assert record.transitions == result.dataset.num_transitions <= size
        assert record.recipe_stats["recipe"] == f"locomotion.{kind}"
        assert record.recipe_stats["behaviour_policy"]["role"] == "medium"
        assert load_generated(record.minari_id).sha256() == record.sha256


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5"])
def test_shipped_behaviour_policies_load_and_verify(env_id):
    """The package ships the actors behind the published medium/expert datasets, with their checksums."""
    shipped = L.SHIPPED_BEHAVIOUR_DIR / f"{env_id}-seed0"
    behaviour = load_behaviour(shipped)
    assert behaviour.env_id == env_id
    obs_dim = behaviour.meta["actor_spec"]["obs_dim"]
    for role in ("medium", "expert"):
        actor = behaviour.actor(role)
        assert actor(torch.zeros(1, obs_dim)) is not None
    medium, expert = (behaviour.describe(r)["evaluated_return"] for r in ("medium", "expert"))
    assert medium < expert


def test_shipped_policies_generate_expert_data_but_not_medium_replay(tmp_path):
    """With no local SAC run the recipes fall back to the shipped actors; medium-replay then says what it lacks."""
    work = tmp_path / "locomotion" / "hopper-expert-v0"
    work.mkdir(parents=True)
    data = generate("expert", work, 30)
    assert data.num_transitions == 30
    # recorded by its place in the package, not this machine's path (manifests are committed and shared)
    assert data.metadata["behaviour_run"]["directory"] == \
        "yoeo_policies:generation/manifests/locomotion/behaviour/Hopper-v5-seed0"
    with pytest.raises(MediumReplayMissingError, match="medium-replay archive"):
        generate("medium-replay", work, 30)
