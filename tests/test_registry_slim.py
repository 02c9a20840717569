"""Slim checkpoints (q + actor, no value ensemble), ``publish(slim=True)`` and the registry's size budget."""

from __future__ import annotations

import json
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from test_cli_registry import hopper_checkpoint
from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.bc import BCConfig, BCLearner, save_bc_checkpoint
from yoeo_policies.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    MODULES,
    OPTIMIZER_FILE,
    SLIM_MODULES,
    AbsentModule,
    CheckpointError,
    CheckpointMetadata,
    MissingModuleError,
    absent_modules,
    checkpoint_contents,
    load_checkpoint,
    read_config,
    save_checkpoint,
    slim_checkpoint,
)
from yoeo_policies.cli import main
from yoeo_policies.config import YOEOConfig
from yoeo_policies.data.episodes import EpisodeDataset, from_arrays
from yoeo_policies.policies import ActorPolicy, BCPolicy, Critic, NonParametricPolicy, policies_from_learner
from yoeo_policies.registry import (
    SHIPPED_REGISTRY_BUDGET_BYTES,
    Registry,
    RegistryIntegrityError,
    default_policy_kind,
    load_policy,
    registry_size,
    shipped_registry_dir,
)

OBS_DIM, ACT_DIM = 6, 2
LOW, HIGH = np.array([-2.0, 0.0], np.float32), np.array([1.0, 5.0], np.float32)
ACTION_SPACE = gym.spaces.Box(LOW, HIGH, dtype=np.float32)
OBS_SPACE = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64)


def small_learner(seed: int = 0) -> YOEOLearner:
    config = YOEOConfig(seed=seed)
    config.value.hidden = config.action_value.hidden = config.actor.hidden = (16, 16)
    config.value.feature_dim, config.value.num_cosines = 8, 8
    config.value.ensemble_size, config.action_value.ensemble_size = 3, 3
    config.nonparametric.num_neighbours = 10
    config.nonparametric.index = "exact"
    torch.manual_seed(seed)
    return YOEOLearner(OBS_DIM, ACT_DIM, config)


def toy_dataset(episodes: int = 4, steps: int = 60, seed: int = 0) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    return from_arrays(
        [np.cumsum(rng.standard_normal((steps + 1, OBS_DIM)) * 0.3, axis=0) for _ in range(episodes)],
        [rng.uniform(LOW, HIGH, (steps, ACT_DIM)).astype(np.float32) for _ in range(episodes)],
        [rng.standard_normal(steps) for _ in range(episodes)],
        [np.zeros(steps, bool) for _ in range(episodes)],
        [np.r_[np.zeros(steps - 1, bool), True] for _ in range(episodes)],
        dataset_id="toy-v0", env_id="Toy-v0",
    )


@pytest.fixture()
def dataset() -> EpisodeDataset:
    return toy_dataset()


@pytest.fixture()
def full(tmp_path: Path, dataset: EpisodeDataset) -> Path:
    """A full YOEO checkpoint (all four networks) that records the toy dataset."""
    actor, _, _ = policies_from_learner(small_learner(), dataset, "Toy-v0", OBS_SPACE, ACTION_SPACE)
    return actor.save_pretrained(tmp_path / "run" / "checkpoint")


@pytest.fixture()
def slim(full: Path, tmp_path: Path) -> Path:
    return slim_checkpoint(full, tmp_path / "slim")


@pytest.fixture()
def isolated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("YOEO_REGISTRY_DIR", str(tmp_path / "user-registry"))
    monkeypatch.delenv("YOEO_ALLOW_HUB", raising=False)
    return tmp_path / "user-registry"


def observations(n: int = 32, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((n, OBS_DIM)) * 0.8


def edit_config(directory: Path, edit) -> None:
    path = directory / CONFIG_FILE
    config = json.loads(path.read_text())
    edit(config)
    path.write_text(json.dumps(config))


def flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def bc_checkpoint(directory: Path, include_optimizer: bool = False) -> Path:
    torch.manual_seed(0)
    learner = BCLearner(OBS_DIM, ACT_DIM, BCConfig(hidden=(16, 16)))
    metadata = CheckpointMetadata(env_id="Toy-v0", observation_space=OBS_SPACE, action_space=ACTION_SPACE)
    return save_bc_checkpoint(directory, learner, metadata, include_optimizer=include_optimizer)


# ------------------------------------------------------------------------------------------ slim checkpoints


def test_a_slim_checkpoint_holds_q_and_actor_bit_for_bit_and_says_so(full: Path, slim: Path) -> None:
    full_tensors, slim_tensors = load_file(full / MODEL_FILE), load_file(slim / MODEL_FILE)
    assert {k.split(".", 1)[0] for k in full_tensors} == set(MODULES)
    assert {k.split(".", 1)[0] for k in slim_tensors} == set(SLIM_MODULES)
    assert sorted(slim_tensors) == sorted(k for k in full_tensors if k.split(".", 1)[0] in SLIM_MODULES)
    for key, value in slim_tensors.items():
        assert value.dtype == full_tensors[key].dtype and torch.equal(value, full_tensors[key]), key

    full_config, slim_config = read_config(full), read_config(slim)
    assert full_config["modules"] == list(MODULES) and "full_checkpoint" not in full_config
    assert slim_config["modules"] == ["q", "actor"] and slim_config["optimizer"] is None
    record = slim_config["full_checkpoint"]
    assert record["files"] == full_config["files"] and record["versions"] == full_config["versions"]
    assert Path(os.path.expanduser(record["path"])).resolve() == full.resolve()
    for key in ("yoeo_config", "dims", "env_id", "observation_space", "action_space", "adapter", "dataset"):
        assert slim_config[key] == full_config[key], key

    contents = checkpoint_contents(slim_config)
    assert contents.slim and contents.omitted == ("value", "value_target") and not contents.optimizer_state
    assert not checkpoint_contents(full_config).slim


def test_slim_policies_act_and_score_exactly_like_the_full_ones(full: Path, slim: Path,
                                                                dataset: EpisodeDataset) -> None:
    obs = observations()
    actor_full, actor_slim = ActorPolicy.from_pretrained(full), ActorPolicy.from_pretrained(slim)
    assert np.array_equal(actor_full.act(obs), actor_slim.act(obs))
    assert np.array_equal(actor_full(obs[0]), actor_slim(obs[0]))

    np_full = NonParametricPolicy.from_pretrained(full, dataset=dataset, index="exact")
    np_slim = NonParametricPolicy.from_pretrained(slim, dataset=dataset, index="exact")
    assert np.array_equal(np_full.act(obs), np_slim.act(obs))
    assert torch.equal(np_full.select(torch.as_tensor(obs, dtype=torch.float32)),
                       np_slim.select(torch.as_tensor(obs, dtype=torch.float32)))

    critic_full, critic_slim = Critic.from_pretrained(full), Critic.from_pretrained(slim)
    actions = np.random.default_rng(2).uniform(LOW, HIGH, (len(obs), ACT_DIM)).astype(np.float32)
    assert np.array_equal(critic_full.q_values(obs, actions), critic_slim.q_values(obs, actions))
    assert np.array_equal(critic_full.min_q(obs, actions), critic_slim.min_q(obs, actions))
    assert critic_full.value_quantiles(obs, [0.1, 0.5, 0.9]).shape == (3, len(obs), 3)


def test_the_value_ensemble_of_a_slim_checkpoint_is_a_clear_error(full: Path, slim: Path) -> None:
    critic = Critic.from_pretrained(slim)
    full_sha = read_config(full)["files"][MODEL_FILE]["sha256"]
    with pytest.raises(MissingModuleError, match=r"Critic\.value_quantiles needs the value ensemble .*published "
                                                 r"without the value ensemble: it holds q, actor only") as info:
        critic.value_quantiles(observations(4), [0.5])
    message = str(info.value)
    assert str(slim) in message and full_sha in message and "full checkpoint" in message
    assert info.value.module == "value" and info.value.modules == ("q", "actor")
    assert isinstance(info.value, CheckpointError)

    learner, _ = load_checkpoint(slim)
    assert absent_modules(learner) == ("value", "value_target")
    assert isinstance(learner.value, AbsentModule) and list(learner.value.parameters()) == []
    with pytest.raises(MissingModuleError, match="published without the value ensemble"):
        learner.value.ensemble_size
    with pytest.raises(MissingModuleError, match="the value ensemble's target"):
        learner.value_target(torch.zeros(1, OBS_DIM), torch.zeros(1, 1, 1))
    assert not hasattr(learner.value, "ensemble_size")  # an AttributeError too
    with pytest.raises(MissingModuleError, match=r"resuming training .*published without the value ensemble"):
        load_checkpoint(slim, load_optimizer=True)


def test_an_actor_only_slim_checkpoint_refuses_q_users_at_load(full: Path, tmp_path: Path,
                                                               dataset: EpisodeDataset) -> None:
    only_actor = slim_checkpoint(full, tmp_path / "actor-only", modules=["actor"])
    assert read_config(only_actor)["modules"] == ["actor"]
    obs = observations()
    assert np.array_equal(ActorPolicy.from_pretrained(only_actor).act(obs), ActorPolicy.from_pretrained(full).act(obs))
    with pytest.raises(MissingModuleError, match="NonParametricPolicy needs the Q ensemble"):
        NonParametricPolicy.from_pretrained(only_actor, dataset=dataset)
    with pytest.raises(MissingModuleError, match="Critic needs the Q ensemble"):
        Critic.from_pretrained(only_actor)
    only_q = slim_checkpoint(full, tmp_path / "q-only", modules=["q"])
    with pytest.raises(MissingModuleError, match="ActorPolicy needs the actor"):
        ActorPolicy.from_pretrained(only_q)
    assert default_policy_kind(only_q) == "nonparametric" and default_policy_kind(only_actor) == "actor"
    for bad in (["value"], [], ["q", "bogus"], "actor"):
        with pytest.raises(ValueError):
            slim_checkpoint(full, tmp_path / "bad", modules=bad)
    with pytest.raises(CheckpointError, match="holds actor only, not q"):
        slim_checkpoint(only_actor, tmp_path / "more", modules=["q", "actor"])
    with pytest.raises(ValueError, match="is the source"):
        slim_checkpoint(full, full)


def test_slim_learners_save_slim_again_and_never_claim_what_they_lack(slim: Path, tmp_path: Path) -> None:
    actor = ActorPolicy.from_pretrained(slim)
    again = actor.save_pretrained(tmp_path / "again")
    config = read_config(again)
    assert config["modules"] == ["q", "actor"]
    assert config["full_checkpoint"] == read_config(slim)["full_checkpoint"]
    assert load_file(again / MODEL_FILE).keys() == load_file(slim / MODEL_FILE).keys()
    with pytest.raises(MissingModuleError, match="save_checkpoint needs the value ensemble"):
        save_checkpoint(tmp_path / "claims", actor.learner, modules=MODULES)
    with pytest.raises(ValueError, match="holds no optimiser state"):
        save_checkpoint(tmp_path / "opt", small_learner(), modules=SLIM_MODULES, include_optimizer=True)
    assert not (tmp_path / "claims").exists() and not (tmp_path / "opt").exists()


def test_old_checkpoints_without_a_modules_entry_are_full(full: Path) -> None:
    edit_config(full, lambda c: c.pop("modules"))
    learner, _ = load_checkpoint(full)
    assert absent_modules(learner) == ()
    assert Critic.from_pretrained(full).value_quantiles(observations(2), [0.5]).shape == (3, 2, 1)
    assert checkpoint_contents(read_config(full)).modules == MODULES


SLIM_DAMAGE = {
    "flipped byte": (lambda d: flip_byte(d / MODEL_FILE), r"sha256 .* records .*corrupted or altered"),
    "model deleted": (lambda d: (d / MODEL_FILE).unlink(), r"model.safetensors is missing"),
    "claims the value ensemble": (lambda d: edit_config(d, lambda c: c.update(modules=list(MODULES))),
                                  r"does not match the networks .*missing \['value\."),
    "hides the q ensemble": (lambda d: edit_config(d, lambda c: c.update(modules=["actor"])),
                             r"holds tensors of networks its config.json does not list under 'modules' "
                             r"\(actor\): \['q\."),
    "unknown module": (lambda d: edit_config(d, lambda c: c.update(modules=["q", "critic"])),
                       r"modules must be distinct names among .*the checkpoint is corrupted"),
    "modules not a list": (lambda d: edit_config(d, lambda c: c.update(modules="q,actor")),
                           r"modules must be a list .*the checkpoint is corrupted"),
    "shape mismatch": (lambda d: edit_config(d, lambda c: c["dims"].update(obs_dim=7)),
                       r"shape mismatch .*q\."),
}


@pytest.mark.parametrize("damage", list(SLIM_DAMAGE))
def test_a_tampered_slim_checkpoint_is_a_clear_error(slim: Path, damage: str) -> None:
    apply, message = SLIM_DAMAGE[damage]
    apply(slim)
    with pytest.raises(CheckpointError, match=message):
        ActorPolicy.from_pretrained(slim)


def test_a_full_tensor_file_under_a_slim_config_is_refused(full: Path, slim: Path) -> None:
    full_files = read_config(full)["files"]
    (slim / MODEL_FILE).write_bytes((full / MODEL_FILE).read_bytes())
    edit_config(slim, lambda c: c.update(files=full_files))  # consistent checksums, but the wrong networks
    with pytest.raises(CheckpointError, match=r"does not list under 'modules' \(q, actor\): \['value\."):
        load_checkpoint(slim)


def test_slim_is_about_a_fifth_of_the_full_checkpoint_at_adroit_sizes(tmp_path: Path) -> None:
    torch.manual_seed(0)
    learner = YOEOLearner(39, 28, YOEOConfig())  # AdroitHandDoor-v1, the paper's networks
    full = save_checkpoint(tmp_path / "full", learner)
    slim = slim_checkpoint(full, tmp_path / "slim")
    full_bytes = (full / MODEL_FILE).stat().st_size
    slim_bytes = (slim / MODEL_FILE).stat().st_size
    params = {name: sum(p.numel() for p in getattr(learner, name).parameters()) for name in ("q", "actor")}
    assert slim_bytes < full_bytes * 0.25
    assert 4 * sum(params.values()) <= slim_bytes < 4 * sum(params.values()) + 50_000  # float32 + header
    assert 8.5e6 < full_bytes < 9.5e6 and 1.9e6 < slim_bytes < 2.1e6


# --------------------------------------------------------------------------------------------------- registry


def test_publish_slim_round_trips_through_load_policy(full: Path, dataset: EpisodeDataset, isolated: Path) -> None:
    registry = Registry(isolated)
    entry = registry.publish(full.parent, "yoeo/toy-slim", slim=True, policy_kind="nonparametric")
    assert entry.slim is True and entry.policy_kind == "nonparametric"
    assert entry.contents["modules"] == ["q", "actor"] and entry.contents["omitted"] == ["value", "value_target"]
    manifest = json.loads((entry.path / "manifest.json").read_text())
    assert manifest["contents"]["slim"] is True
    assert manifest["contents"]["full_checkpoint"]["files"] == read_config(full)["files"]
    assert (entry.path / MODEL_FILE).stat().st_size < (full / MODEL_FILE).stat().st_size / 2
    card = entry.model_card.read_text()
    assert "## Contents" in card and "Slim revision" in card and "lacks `value`" in card
    assert read_config(full)["files"][MODEL_FILE]["sha256"] in card

    obs = observations()
    slim_np = load_policy("yoeo/toy-slim", dataset=dataset, index="exact")
    assert isinstance(slim_np, NonParametricPolicy)
    assert np.array_equal(slim_np.act(obs), NonParametricPolicy.from_pretrained(full, dataset=dataset,
                                                                                  index="exact").act(obs))
    assert np.array_equal(load_policy("yoeo/toy-slim", kind="actor").act(obs),
                          ActorPolicy.from_pretrained(full).act(obs))
    with pytest.raises(MissingModuleError, match="published without the value ensemble"):
        load_policy("yoeo/toy-slim", kind="critic").value_quantiles(obs, [0.5])

    bare = registry.publish(full, "yoeo/toy-full")
    assert bare.slim is False and bare.contents["omitted"] == []
    assert "Full checkpoint: every YOEO network" in bare.model_card.read_text()


def test_publish_slim_drops_optimizer_state_and_keeps_what_the_kind_needs(tmp_path: Path, isolated: Path) -> None:
    source = save_checkpoint(tmp_path / "resumable", small_learner(), include_optimizer=True)
    registry = Registry(isolated)
    entry = registry.publish(source, "yoeo/toy", slim=True, modules=["actor"])
    assert sorted(p.name for p in entry.path.iterdir()) == sorted([CONFIG_FILE, "README.md", "manifest.json", MODEL_FILE])
    assert entry.contents["modules"] == ["actor"] and entry.contents["optimizer_state"] is False
    assert "this revision has no Q ensemble" in entry.model_card.read_text()
    with pytest.raises(ValueError, match=r"policy kind 'nonparametric' needs the Q ensemble .*would hold actor only"):
        registry.publish(source, "yoeo/toy", slim=True, modules=["actor"], policy_kind="nonparametric")
    with pytest.raises(ValueError, match="pass slim=True"):
        registry.publish(source, "yoeo/toy", modules=["actor"])
    with pytest.raises(ValueError, match="non-empty subset of q, actor"):
        registry.publish(source, "yoeo/toy", slim=True, modules=["value"])
    assert registry.revisions("yoeo/toy") == ["r1"]
    # a slim revision republished (attach_results, or --slim again) stays what it is
    again = registry.publish(entry.path, "yoeo/toy", slim=True)
    assert again.contents["modules"] == ["actor"]
    assert (again.path / MODEL_FILE).read_bytes() == (entry.path / MODEL_FILE).read_bytes()
    assert (again.path / CONFIG_FILE).read_bytes() == (entry.path / CONFIG_FILE).read_bytes()
    with pytest.raises(ValueError, match="policy kind 'critic' needs the Q ensemble .*is a slim checkpoint"):
        registry.publish(entry.path, "yoeo/toy", policy_kind="critic")


def test_a_tampered_slim_revision_is_refused(full: Path, isolated: Path) -> None:
    entry = Registry(isolated).publish(full, "yoeo/toy", slim=True)
    flip_byte(entry.path / MODEL_FILE)
    with pytest.raises(RegistryIntegrityError, match="corrupted or altered"):
        load_policy("yoeo/toy")
    entry = Registry(isolated).publish(full, "yoeo/toy2", slim=True)
    edit_config(entry.path, lambda c: c.update(modules=list(MODULES)))
    with pytest.raises(RegistryIntegrityError, match=r"config.json has .*(truncated|corrupted) or altered"):
        load_policy("yoeo/toy2")


def test_slim_is_a_no_op_for_bc_without_optimizer_state(tmp_path: Path, isolated: Path) -> None:
    registry = Registry(isolated)
    plain = bc_checkpoint(tmp_path / "bc")
    entry = registry.publish(plain, "yoeo/bc", slim=True)
    for name in (CONFIG_FILE, MODEL_FILE):
        assert (entry.path / name).read_bytes() == (plain / name).read_bytes()
    assert entry.slim is True and entry.policy_kind == "bc" and entry.contents["modules"] == ["policy"]
    assert "Slim revision: one behaviour-cloning policy network" in entry.model_card.read_text()

    resumable = bc_checkpoint(tmp_path / "bc-opt", include_optimizer=True)
    assert registry.publish(resumable, "yoeo/bc").slim is False
    slimmed = registry.publish(resumable, "yoeo/bc", slim=True)
    assert slimmed.slim is True and not (slimmed.path / OPTIMIZER_FILE).exists()
    kept, source = load_file(slimmed.path / MODEL_FILE), load_file(resumable / MODEL_FILE)
    assert kept.keys() == source.keys() and all(torch.equal(kept[k], source[k]) for k in kept)
    obs = observations()
    assert np.array_equal(load_policy("yoeo/bc").act(obs), BCPolicy.from_pretrained(resumable).act(obs))
    with pytest.raises(ValueError, match="modules= applies to YOEO checkpoints only"):
        registry.publish(plain, "yoeo/bc", slim=True, modules=["actor"])


# ------------------------------------------------------------------------------------------------------ size


def _walk_bytes(root: Path) -> tuple[int, int]:
    sizes = [Path(base, name).lstat().st_size for base, _, files in os.walk(root) for name in files]
    return sum(sizes), len(sizes)


def test_registry_size_counts_every_file_and_each_revision(full: Path, tmp_path: Path, isolated: Path) -> None:
    registry = Registry(isolated)
    slim_entry = registry.publish(full, "yoeo/toy", slim=True)
    full_entry = registry.publish(full, "yoeo/toy", revision="full")
    size = registry_size(isolated)
    assert (size.total_bytes, size.file_count) == _walk_bytes(isolated)
    by_id = {r.id: r for r in size.revisions}
    assert set(by_id) == {"yoeo/toy@r1", "yoeo/toy@full"}
    assert by_id["yoeo/toy@r1"].slim is True and by_id["yoeo/toy@full"].slim is False
    assert by_id["yoeo/toy@r1"].bytes == sum(p.stat().st_size for p in slim_entry.path.iterdir())
    assert by_id["yoeo/toy@r1"].bytes < by_id["yoeo/toy@full"].bytes
    assert size.other_bytes == size.total_bytes - by_id["yoeo/toy@r1"].bytes - by_id["yoeo/toy@full"].bytes > 0
    assert size.within(size.total_bytes + 1) and not size.within(size.total_bytes)
    assert registry_size(tmp_path / "nowhere").total_bytes == 0
    assert "yoeo/toy@r1" in size.table(10**6) and "within" in size.table(10**6)
    del full_entry


def test_the_shipped_registry_stays_under_its_budget_and_holds_slim_revisions_only() -> None:
    root = shipped_registry_dir()
    size = registry_size(root)
    total, count = _walk_bytes(root)
    assert (size.total_bytes, size.file_count) == (total, count)
    assert size.total_bytes >= (root / "README.md").stat().st_size > 0  # the real files, README included
    assert size.total_bytes < SHIPPED_REGISTRY_BUDGET_BYTES == 30_000_000, size.table(SHIPPED_REGISTRY_BUDGET_BYTES)
    assert [r.id for r in size.revisions if r.slim is not True] == [], "publish shipped policies with --slim"


def test_cli_publish_slim_and_registry_size(full: Path, tmp_path: Path, isolated: Path, capsys) -> None:
    assert main(["publish", str(full.parent), "--id", "yoeo/toy", "--slim"]) == 0
    out = capsys.readouterr().out
    assert "published yoeo/toy@r1" in out and "slim checkpoint: holds q, actor, lacks value, value_target" in out
    assert main(["publish", str(full), "--id", "yoeo/toy", "--slim", "--slim-modules", "actor"]) == 0
    assert "holds actor, lacks value, value_target, q" in capsys.readouterr().out
    assert Registry(isolated).resolve("yoeo/toy@r2").contents["modules"] == ["actor"]

    assert main(["registry", "size", "--registry", str(isolated), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["total_bytes"] == _walk_bytes(isolated)[0] and report["budget_bytes"] is None
    assert [r["id"] for r in report["revisions"]] == ["yoeo/toy@r1", "yoeo/toy@r2"]
    assert main(["registry", "size", "--registry", str(isolated), "--budget-mb", "0.001"]) == 1
    assert "OVER" in capsys.readouterr().out
    assert main(["registry", "size"]) == 0
    assert "budget 30,000,000 bytes (30 MB): within" in capsys.readouterr().out
    assert main(["publish", str(full), "--id", "yoeo/toy", "--slim-modules", "actor"]) == 2
    assert "pass --slim with it" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ float16 storage


def test_a_float16_slim_copy_is_half_the_size_and_loads_the_rounded_weights(full: Path, tmp_path: Path,
                                                                            dataset: EpisodeDataset) -> None:
    half = slim_checkpoint(full, tmp_path / "half", storage_dtype="float16")
    single = slim_checkpoint(full, tmp_path / "single")
    config = read_config(half)
    assert config["storage_dtype"] == "float16" and "storage_dtype" not in read_config(single)
    assert checkpoint_contents(config, half).storage_dtype == "float16"
    stored = load_file(half / MODEL_FILE)
    assert {t.dtype for t in stored.values()} == {torch.float16}
    single_bytes = sum(t.nbytes for t in load_file(single / MODEL_FILE).values())
    assert 2 * sum(t.nbytes for t in stored.values()) == single_bytes
    assert (half / MODEL_FILE).stat().st_size < (single / MODEL_FILE).stat().st_size

    source, _ = load_checkpoint(full)
    loaded, _ = load_checkpoint(half)
    for name in SLIM_MODULES:
        for (key, want), got in zip(getattr(source, name).state_dict().items(),
                                    getattr(loaded, name).state_dict().values()):
            assert got.dtype == torch.float32, key
            assert torch.equal(got, want.to(torch.float16).float()), key
    obs = observations()
    rounded = ActorPolicy.from_pretrained(half).act(obs)
    exact = ActorPolicy.from_pretrained(full).act(obs)
    assert np.abs(rounded - exact).max() < 5e-3 and not np.array_equal(rounded, exact)
    assert NonParametricPolicy.from_pretrained(half, dataset=dataset, index="exact").act(obs).shape == exact.shape
    # a float16 source copied back to float32 says float32: its tensors are float32 now (still rounded)
    back = slim_checkpoint(half, tmp_path / "back")
    assert "storage_dtype" not in read_config(back)
    assert np.array_equal(ActorPolicy.from_pretrained(back).act(obs), rounded)


def test_float16_storage_refuses_what_it_cannot_hold_and_what_was_altered(full: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="storage_dtype must be one of float32, float16, got 'bfloat16'"):
        slim_checkpoint(full, tmp_path / "bf", storage_dtype="bfloat16")
    learner, metadata = load_checkpoint(full)
    with torch.no_grad():
        learner.q.net.layers[0].weight[0, 0, 0] = 1e6
    big = save_checkpoint(tmp_path / "big", learner, metadata)
    with pytest.raises(ValueError, match=r"q\.net\.layers\.0\.weight holds values up to 1e\+06 .* beyond float16"):
        slim_checkpoint(big, tmp_path / "big-half", storage_dtype="float16")
    assert not (tmp_path / "big-half").exists()

    half = slim_checkpoint(full, tmp_path / "half", storage_dtype="float16")
    edit_config(half, lambda c: c.pop("storage_dtype"))
    with pytest.raises(CheckpointError, match="holds tensors that are not float32, the storage dtype its config"):
        load_checkpoint(half)
    edit_config(half, lambda c: c.update(storage_dtype="float8"))
    with pytest.raises(CheckpointError, match="records storage_dtype 'float8'; known: float32, float16"):
        load_checkpoint(half)


def test_publish_stores_float16_and_the_cli_scores_the_copy_it_publishes(full: Path, tmp_path: Path,
                                                                        isolated: Path, capsys) -> None:
    registry = Registry(isolated)
    with pytest.raises(ValueError, match="pass slim=True with it"):
        registry.publish(full, "yoeo/toy-half", storage_dtype="float16")
    entry = registry.publish(full, "yoeo/toy-half", slim=True, storage_dtype="float16")
    assert entry.contents["storage_dtype"] == "float16" and entry.slim
    assert "stored as float16" in entry.model_card.read_text()
    assert read_config(entry.path)["full_checkpoint"]["files"] == read_config(full)["files"]
    # a float16 slim revision republished as float16 is copied unchanged; asked for float32 it is converted
    again = registry.publish(entry.path, "yoeo/toy-half", slim=True, storage_dtype="float16")
    assert (again.path / MODEL_FILE).read_bytes() == (entry.path / MODEL_FILE).read_bytes()
    assert registry.publish(entry.path, "yoeo/toy-half", slim=True).contents["storage_dtype"] == "float32"

    hopper = hopper_checkpoint(tmp_path / "hopper" / "checkpoint")
    results = tmp_path / "eval.json"
    results.write_text("{}")
    assert main(["publish", str(hopper), "--id", "yoeo/h", "--slim", "--storage-dtype", "float16",
                 "--results", str(results)]) == 2
    assert "use --evaluate, which scores the copy it publishes" in capsys.readouterr().err
    assert main(["publish", str(hopper), "--id", "yoeo/h", "--storage-dtype", "float16"]) == 2
    assert "pass --slim with it" in capsys.readouterr().err
    assert main(["publish", str(hopper), "--id", "yoeo/h", "--slim", "--storage-dtype", "float16", "--evaluate",
                 "--episodes", "2", "--backend", "gymnasium"]) == 0
    capsys.readouterr()
    published = registry.resolve("yoeo/h")
    assert published.contents["storage_dtype"] == "float16"
    assert read_config(published.path)["full_checkpoint"]["path"].endswith("hopper/checkpoint")
    scored = published.read_eval_results()
    assert scored["checkpoint_files"] == read_config(published.path)["files"]
    import evaluation

    rerun = evaluation.evaluate(load_policy("yoeo/h", kind="actor"), "Hopper-v5", episodes=2, backend="gymnasium")
    full_run = evaluation.evaluate(ActorPolicy.from_pretrained(hopper), "Hopper-v5", episodes=2, backend="gymnasium")
    assert [e["return"] for e in scored["episodes"]] == [r.episode_return for r in rerun.records]
    assert [r.episode_return for r in rerun.records] != [r.episode_return for r in full_run.records]
