"""The behaviour-cloning baseline: what it learns, its checkpoint, its policy, the registry and the command line."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from yoeo_policies import ActorConfig, BCConfig, YOEOConfig, load_policy, train_bc
from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.bc import BCLearner, StateActionSampler, load_bc_checkpoint, save_bc_checkpoint
from yoeo_policies.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    AlgorithmMismatchError,
    CheckpointError,
    save_checkpoint,
)
from yoeo_policies.cli import main
from yoeo_policies.data import contextual_bandit_dataset, from_arrays
from yoeo_policies.data.adapters import adapter_for_space
from yoeo_policies.data.synthetic import contextual_bandit_best_action, contextual_bandit_reward
from yoeo_policies.policies import ActorPolicy, BCPolicy, Critic, NonParametricPolicy
from yoeo_policies.registry import Registry
from yoeo_policies.spaces import spaces_equal

STATES = np.array([[-0.7, 0.3], [-0.4, -0.8], [-0.1, 0.5], [0.2, -0.2], [0.5, 0.1], [0.8, -0.5]], np.float32)


def small_config(steps: int, **overrides) -> BCConfig:
    return BCConfig(**{"hidden": (64, 64), "lr": 1e-3, "steps": steps, "log_interval": max(1, steps // 4),
                       **overrides})


@pytest.fixture(scope="module")
def bandit(tmp_path_factory):
    """BC trained on the contextual bandit, whose behaviour picks -0.8, 0 or +0.8 at random in every state."""
    dataset = contextual_bandit_dataset(num_samples=2000, seed=0)
    out = tmp_path_factory.mktemp("bc-bandit")
    config = small_config(1000)
    result = train_bc(dataset, config, out_dir=out, device="cpu", progress=False)
    return dataset, config, result, out


def yoeo_checkpoint(directory: Path, obs_dim: int = 2, act_dim: int = 1) -> Path:
    config = YOEOConfig()
    config.value.hidden = config.action_value.hidden = config.actor.hidden = (8, 8)
    config.value.feature_dim, config.value.num_cosines = 4, 4
    config.value.ensemble_size = config.action_value.ensemble_size = 2
    return save_checkpoint(directory, YOEOLearner(obs_dim, act_dim, config))


# ------------------------------------------------------------------------------------------------ what it learns


def test_bc_reproduces_the_behaviour_mean_action_not_the_best_in_support_one(bandit) -> None:
    dataset, _, result, _ = bandit
    actions = dataset.state_action_pairs()[1]
    actions_bc = result.policy.act(STATES)
    # the MSE minimiser is E[a | s], which here is the mixture's mean ~0 in every state ...
    np.testing.assert_allclose(actions_bc, np.full_like(actions_bc, actions.mean()), atol=0.15)
    # ... a poor action (reward ~1e-3), where YOEO's policies pick the best cluster (test_trainer.py)
    best = contextual_bandit_best_action(STATES)
    assert np.all(np.abs(actions_bc - best) > 0.6)
    assert np.all(contextual_bandit_reward(STATES, actions_bc) < 0.1)
    # its error is the behaviour's irreducible spread: it fits the conditional mean, nothing else
    variance = float(actions.var())
    assert variance - 0.01 < result.dataset_mse < variance + 0.02, (result.dataset_mse, variance)


def test_bc_fits_a_state_dependent_behaviour_in_the_action_space_units() -> None:
    rng = np.random.default_rng(0)
    n = 2000
    unit = rng.uniform(-1.0, 1.0, (n, 2))
    observations = np.stack([50.0 * unit[:, 0], 100.0 + 5.0 * unit[:, 1]], axis=1).astype(np.float32)
    actions = np.clip(1.5 * unit[:, :1] + 0.02 * rng.standard_normal((n, 1)), -2.0, 2.0).astype(np.float32)
    dataset = from_arrays([observations[i:i + 2] for i in range(0, n, 2)], [actions[i:i + 1] for i in range(0, n, 2)],
                          [np.zeros(1)] * (n // 2), [np.array([True])] * (n // 2), [np.array([False])] * (n // 2))
    space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
    with pytest.raises(ValueError, match="outside the action bounds"):
        train_bc(dataset, small_config(1), device="cpu", progress=False)
    result = train_bc(dataset, small_config(1000), device="cpu", progress=False, action_space=space)

    states = dataset.state_action_pairs()[0]
    learner = result.learner
    np.testing.assert_allclose(learner.obs_mean.numpy(), states.mean(0), rtol=1e-5)
    np.testing.assert_allclose(learner.obs_std.numpy(), states.std(0) + 1e-3, rtol=1e-4)
    probe = np.array([[-40.0, 97.0], [-10.0, 104.0], [0.0, 100.0], [25.0, 101.0], [45.0, 96.0]], np.float32)
    np.testing.assert_allclose(result.policy.act(probe)[:, 0], 1.5 * probe[:, 0] / 50.0, atol=0.15)
    assert result.policy.action_space == space and np.all(np.abs(result.policy.act(probe)) <= 2.0)


def test_config_defaults_are_yoeo_actor_and_corl_bc_and_round_trip() -> None:
    config, actor = BCConfig(), ActorConfig()
    assert (config.hidden, config.lr, config.adam_eps) == (actor.hidden, actor.lr, actor.adam_eps)
    assert (config.batch_size, config.steps, config.normalize_observations) == (256, 1_000_000, True)
    learner = BCLearner(11, 3, config)
    assert [tuple(layer.weight.shape[1:]) for layer in learner.actor.net.layers] == [(11, 256), (256, 256), (256, 3)]
    custom = BCConfig(hidden=[32], steps=5, seed=3)
    assert custom.hidden == (32,) and BCConfig.from_dict(json.loads(json.dumps(custom.to_dict()))) == custom
    with pytest.raises(ValueError, match="unknown BCConfig field"):
        BCConfig.from_dict({"hiden": [32]})
    for bad, field in (({"batch_size": 0}, "batch_size"), ({"hidden": ()}, "hidden"), ({"lr": 0.0}, "lr"),
                       ({"observation_std_eps": 0.0}, "observation_std_eps"), ({"capture": "yes"}, "capture")):
        with pytest.raises(ValueError, match=f"invalid BCConfig: {field}"):
            BCConfig(**bad)


def test_the_same_seed_gives_the_same_network_and_another_seed_another() -> None:
    dataset = contextual_bandit_dataset(num_samples=300, seed=1)
    runs = [train_bc(dataset, small_config(50, hidden=(16,), seed=seed), device="cpu", progress=False).learner
            for seed in (4, 4, 5)]
    weights = [torch.cat([p.flatten() for p in learner.parameters()]) for learner in runs]
    assert torch.equal(weights[0], weights[1]) and not torch.equal(weights[0], weights[2])


# ------------------------------------------------------------------------------------------------ checkpoints


def test_training_writes_its_config_metrics_and_a_bc_checkpoint(bandit) -> None:
    dataset, config, result, out = bandit
    written = json.loads((out / "train_config.json").read_text())
    assert written["algorithm"] == "bc" and BCConfig.from_dict(written["bc"]) == config
    assert written["dataset_sha256"] == dataset.sha256() and written["device"] == "cpu"
    rows = list(csv.DictReader(open(out / "bc_metrics.csv")))
    assert [int(float(r["step"])) for r in rows] == [250, 500, 750, 1000]
    assert [row["bc/loss"] for row in result.history] == [float(r["bc/loss"]) for r in rows]
    assert all(np.isfinite(float(v)) for r in rows for v in r.values())

    checkpoint = out / "checkpoint"
    assert sorted(p.name for p in checkpoint.iterdir()) == [CONFIG_FILE, MODEL_FILE]
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no staging leftovers
    saved = json.loads((checkpoint / CONFIG_FILE).read_text())
    assert saved["algorithm"] == "bc" and BCConfig.from_dict(saved["bc_config"]) == config
    assert saved["dims"] == {"obs_dim": 2, "act_dim": 1} and "yoeo_config" not in saved
    assert saved["dataset"]["sha256"] == dataset.sha256() and saved["dataset"]["id"] == dataset.dataset_id
    assert {"torch", "numpy", "gymnasium", "safetensors", "yoeo_policies"} <= set(saved["versions"])
    assert saved["training"]["steps"] == 1000 and saved["training"]["dataset_mse"] == result.dataset_mse
    assert len(saved["files"][MODEL_FILE]["sha256"]) == 64
    tensors = load_file(checkpoint / MODEL_FILE)  # plain safetensors, no pickle
    assert {"bc.obs_mean", "bc.obs_std"} < set(tensors) and all(k.startswith("bc.") for k in tensors)


def test_checkpoint_round_trip_gives_identical_actions(bandit, tmp_path: Path) -> None:
    _, _, result, out = bandit
    loaded = BCPolicy.from_pretrained(out / "checkpoint")
    np.testing.assert_array_equal(loaded.act(STATES), result.policy.act(STATES))
    assert loaded.env_id is None and loaded.metadata.dataset == result.metadata.dataset
    assert spaces_equal(loaded.action_space, result.policy.action_space)
    again = BCPolicy.from_pretrained(loaded.save_pretrained(tmp_path / "again"))
    np.testing.assert_array_equal(again.act(STATES), loaded.act(STATES))


def test_optimizer_state_resumes_identically(tmp_path: Path) -> None:
    learner = BCLearner(2, 1, small_config(1, hidden=(16,)))
    sampler = StateActionSampler(*contextual_bandit_dataset(num_samples=100, seed=2).state_action_pairs())
    batch = sampler.sample(32)
    learner.update(*batch)
    save_bc_checkpoint(tmp_path / "c", learner, include_optimizer=True)
    resumed, _ = load_bc_checkpoint(tmp_path / "c", load_optimizer=True)
    for network in (learner, resumed):
        network.update(*batch)
    for a, b in zip(learner.parameters(), resumed.parameters()):
        assert torch.equal(a, b)


def _edit(directory: Path, edit) -> None:
    path = directory / CONFIG_FILE
    config = json.loads(path.read_text())
    edit(config)
    path.write_text(json.dumps(config))


def _flip_byte(directory: Path) -> None:
    data = bytearray((directory / MODEL_FILE).read_bytes())
    data[len(data) // 2] ^= 0x01
    (directory / MODEL_FILE).write_bytes(bytes(data))


DAMAGE = {
    "flipped byte": (_flip_byte, r"sha256 .* records .*corrupted or altered"),
    "other widths": (lambda d: _edit(d, lambda c: c["bc_config"].update(hidden=[32, 32])),
                     r"does not match the networks .*shape mismatch"),
    "other dims": (lambda d: _edit(d, lambda c: c["dims"].update(obs_dim=3)), r"shape mismatch"),
    "bad config": (lambda d: _edit(d, lambda c: c["bc_config"].update(batch_size=0)),
                   r"invalid configuration: invalid BCConfig: batch_size"),
    "no config": (lambda d: _edit(d, lambda c: c.pop("bc_config")), r"lacks the 'bc_config' entry"),
    "unknown algorithm": (lambda d: _edit(d, lambda c: c.update(algorithm="bcq")),
                          r"records algorithm 'bcq'; .* reads 'yoeo', 'bc'"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_bc_checkpoints_raise_clear_errors(bandit, tmp_path: Path, damage: str) -> None:
    _, _, result, _ = bandit
    directory = result.policy.save_pretrained(tmp_path / "ckpt")
    apply, message = DAMAGE[damage]
    apply(directory)
    with pytest.raises(CheckpointError, match=message):
        BCPolicy.from_pretrained(directory)


def test_a_bc_checkpoint_is_no_yoeo_checkpoint_and_the_reverse(bandit, tmp_path: Path) -> None:
    dataset, _, _, out = bandit
    bc_dir = out / "checkpoint"
    refusal = r"is a behaviour-cloning \(BC\) checkpoint, not a YOEO one: .*BCPolicy\.from_pretrained"
    with pytest.raises(AlgorithmMismatchError, match=refusal):
        NonParametricPolicy.from_pretrained(bc_dir, dataset=dataset)
    for loader in (ActorPolicy.from_pretrained, Critic.from_pretrained):
        with pytest.raises(AlgorithmMismatchError, match=refusal):
            loader(bc_dir)
    for kind in ("nonparametric", "critic", "actor"):
        with pytest.raises(AlgorithmMismatchError, match=refusal):
            load_policy(out, kind=kind, registry_dir=tmp_path / "registry")

    yoeo_dir = yoeo_checkpoint(tmp_path / "yoeo")
    with pytest.raises(AlgorithmMismatchError, match=r"is a YOEO checkpoint, not a behaviour-cloning \(BC\) one"):
        BCPolicy.from_pretrained(yoeo_dir)
    with pytest.raises(AlgorithmMismatchError, match="is a YOEO checkpoint"):
        load_policy(yoeo_dir, kind="bc", registry_dir=tmp_path / "registry")
    assert isinstance(load_policy(yoeo_dir, registry_dir=tmp_path / "registry"), ActorPolicy)
    with pytest.raises(TypeError, match="BCPolicy needs a BCLearner, got YOEOLearner; use ActorPolicy"):
        BCPolicy(YOEOLearner(2, 1, YOEOConfig()))
    for cls in (ActorPolicy, Critic):
        with pytest.raises(TypeError, match=f"{cls.__name__} needs a YOEOLearner, got BCLearner; use BCPolicy"):
            cls(BCLearner(2, 1, BCConfig(hidden=(4,))))


# ------------------------------------------------------------------------------------------------ policy interface


def test_policy_interface_single_batched_torch_and_dict_observations() -> None:
    space = gym.spaces.Dict({"observation": gym.spaces.Box(-np.inf, np.inf, (3,), np.float64),
                             "goal": gym.spaces.Box(-1.0, 1.0, (2,), np.float64)})
    adapter = adapter_for_space(space)
    action_space = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([1.0, 5.0], np.float32))
    learner = BCLearner(5, 2, BCConfig(hidden=(16, 16)))
    rng = np.random.default_rng(0)
    seen = rng.normal(3.0, 2.0, (100, 5))
    learner.set_observation_statistics(seen)
    policy = BCPolicy(learner, env_id="Toy-v0", observation_space=space, action_space=action_space, adapter=adapter)
    assert policy.env_id == "Toy-v0" and policy.observation_space == space and policy.adapter == adapter

    batch = {"observation": rng.standard_normal((4, 3)), "goal": rng.uniform(-1, 1, (4, 2))}
    single = {key: value[0] for key, value in batch.items()}
    standardised = (adapter(batch) - seen.mean(0)) / (seen.std(0) + 1e-3)
    with torch.no_grad():
        unit = learner.actor(torch.from_numpy(standardised).float()).numpy().astype(np.float64)
    expected = action_space.low + (unit + 1) / 2 * (action_space.high - action_space.low)
    np.testing.assert_allclose(policy.act(batch), expected, atol=1e-6)
    assert policy.act(batch).dtype == np.float32 and all(action_space.contains(a) for a in policy.act(batch))
    np.testing.assert_allclose(policy(single), policy.act(batch)[0], atol=1e-6)
    action, state = policy.predict(single, state="kept", episode_start=True)
    np.testing.assert_array_equal(action, policy(single))
    assert state == "kept"
    torch_batch = {key: torch.from_numpy(value) for key, value in batch.items()}
    as_torch = policy.act(torch_batch)
    assert isinstance(as_torch, torch.Tensor) and as_torch.dtype == torch.float32
    np.testing.assert_allclose(as_torch.numpy(), policy.act(batch), atol=1e-6)
    policy.reset()
    with pytest.raises(ValueError, match="reads dict observations"):
        policy(adapter(single))
    with pytest.raises(ValueError, match="NaN"):
        policy({**single, "goal": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError, match="expected one observation"):
        policy(batch)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_training_on_cuda_is_captured_free_of_host_syncs_and_matches_the_cpu_network() -> None:
    dataset = contextual_bandit_dataset(num_samples=2000, seed=0)
    result = train_bc(dataset, small_config(400, capture="cuda-graph"), device="cuda", progress=False)
    losses = [row["bc/loss"] for row in result.history]
    assert all(np.isfinite(losses)) and losses[-1] < 0.6
    assert result.learner.obs_mean.device.type == "cuda"

    sampler = StateActionSampler(*dataset.state_action_pairs(), device="cuda")
    learner = BCLearner(2, 1, small_config(1)).cuda()
    learner.make_optimizers(capturable=True)
    learner.update(*sampler.sample(256))
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(3):
            learner.update(*sampler.sample(256))
    finally:
        torch.cuda.set_sync_debug_mode("default")

    policy = result.policy
    cuda_actions = policy.act(torch.from_numpy(STATES).cuda())
    assert cuda_actions.device.type == "cuda"
    on_cpu = BCPolicy(result.learner, metadata=result.metadata).to("cpu")
    np.testing.assert_allclose(cuda_actions.cpu().numpy(), on_cpu.act(STATES), atol=1e-5)


# ------------------------------------------------------------------------------------------------ registry and CLI


def test_publish_and_load_policy_round_trip(bandit, tmp_path: Path) -> None:
    _, _, result, out = bandit
    registry = Registry(tmp_path / "registry")
    entry = registry.publish(out, "baselines/bc-bandit")
    assert entry.policy_kind == "bc" and str(entry.id) == "baselines/bc-bandit@r1"
    card = entry.model_card.read_text()
    assert "behaviour-cloning (BC) baseline" in card and "behavior-cloning" in card and "YOEO (You" not in card
    for source in ("baselines/bc-bandit", str(out), str(entry.path)):
        policy = load_policy(source, registry_dir=registry.root)
        assert isinstance(policy, BCPolicy), source
        np.testing.assert_array_equal(policy.act(STATES), result.policy.act(STATES))
    with pytest.raises(ValueError, match="'actor' does not apply .* a 'bc' checkpoint, whose kinds are bc"):
        registry.publish(out, "baselines/bc-bandit", policy_kind="actor")
    with pytest.raises(ValueError, match="'bc' does not apply .* a 'yoeo' checkpoint"):
        registry.publish(yoeo_checkpoint(tmp_path / "yoeo"), "yoeo/toy", policy_kind="bc")
    assert registry.revisions("baselines/bc-bandit") == ["r1"] and registry.find("yoeo/toy") is None


def test_cli_trains_bc_then_evaluates_and_publishes_it(tmp_path: Path, capsys) -> None:
    run, results = tmp_path / "run", tmp_path / "eval.json"
    assert main(["train", "--algorithm", "bc", "--dataset", "synthetic:hopper:300", "--out", str(run),
                 "--device", "cpu", "--steps", "30", "--seed", "2"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["algorithm"] == "bc" and np.isfinite(printed["dataset_mse"])
    written = json.loads((run / "train_config.json").read_text())
    assert written["algorithm"] == "bc" and written["bc"]["steps"] == 30 and written["bc"]["seed"] == 2
    assert written["env_id"] == "Hopper-v5"
    assert main(["evaluate", str(run), "--episodes", "2", "--backend", "gymnasium", "--out", str(results)]) == 0
    assert "Hopper-v5" in capsys.readouterr().out
    evaluated = json.loads(results.read_text())
    assert evaluated["task"] == "Hopper-v5" and len(evaluated["episodes"]) == 2

    registry = tmp_path / "registry"
    assert main(["publish", str(run), "--id", "baselines/bc-hopper", "--results", str(results),
                 "--registry", str(registry)]) == 0
    entry = Registry(registry).resolve("baselines/bc-hopper")
    assert entry.policy_kind == "bc" and entry.episodes == 2 and entry.task == "Hopper-v5"

    capsys.readouterr()
    assert main(["train", "--algorithm", "bc", "--dataset", "synthetic:hopper:300", "--out", str(tmp_path / "x"),
                 "--q-steps", "3"]) == 2
    assert "--q-steps applies only to --algorithm yoeo" in capsys.readouterr().err
    assert main(["train", "--dataset", "synthetic:hopper:300", "--out", str(tmp_path / "y"), "--steps", "3"]) == 2
    assert "--steps applies to --algorithm bc" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
