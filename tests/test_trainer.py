"""`train` end to end: what it writes, and that both YOEO policies find the best in-support action."""

from __future__ import annotations

import csv
import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from yoeo_policies import BCConfig, YOEOConfig, train
from yoeo_policies.data import collect_hopper_dataset, contextual_bandit_dataset
from yoeo_policies.data.synthetic import contextual_bandit_best_action, contextual_bandit_reward
from yoeo_policies.policies import ActorPolicy, NonParametricPolicy, policies_from_learner
from yoeo_policies.trainer import seed_everything, training_generator


def tiny_config(steps: int, **overrides) -> YOEOConfig:
    config = YOEOConfig(**overrides)
    config.value.hidden = config.action_value.hidden = config.actor.hidden = (64, 64)
    config.value.ensemble_size = config.action_value.ensemble_size = 2
    config.value.steps = config.action_value.steps = steps
    config.log_interval = max(1, steps // 4)
    return config


@pytest.fixture(scope="module")
def bandit_run():
    torch.manual_seed(0)
    dataset = contextual_bandit_dataset(num_samples=2000, seed=0)
    config = tiny_config(1500, n_step=1)
    config.value.lr = 1e-3
    config.nonparametric.num_neighbours = 30
    result = train(dataset, config, device="cpu", progress=False)
    return dataset, result


def test_both_policies_choose_the_best_in_support_action_where_cloning_does_not(bandit_run):
    dataset, result = bandit_run
    actor, nonparametric, critic = policies_from_learner(result.learner, dataset, None, None, None)
    states = np.array([[-0.7, 0.3], [-0.4, -0.8], [0.5, 0.1], [0.8, -0.5], [0.3, 0.9]], np.float32)
    best = contextual_bandit_best_action(states)
    cloned = dataset.state_action_pairs()[1].mean(0, keepdims=True).repeat(len(states), 0)  # BC's mean action
    assert np.all(contextual_bandit_reward(states, cloned) < 0.1)
    for policy in (actor, nonparametric):
        actions = policy.act(states)
        assert np.all(np.abs(actions - best) < 0.2), (type(policy).__name__, actions.ravel())
        assert np.all(contextual_bandit_reward(states, actions) > 0.6)
    # the critic ranks the best cluster above the others
    q = critic.min_q(states, best)
    for other in (-best, np.zeros_like(best)):
        assert np.all(q > critic.min_q(states, other))


def test_training_writes_config_metrics_diagnostics_and_a_loadable_checkpoint(tmp_path):
    dataset = collect_hopper_dataset(num_steps=400, seed=1)
    env = gym.make("Hopper-v5")
    config = tiny_config(12)
    config.diagnostics_states = 200
    result = train(dataset, config, out_dir=tmp_path, device="cpu", progress=False,
                   observation_space=env.observation_space, action_space=env.action_space)
    written = json.loads((tmp_path / "train_config.json").read_text())
    assert YOEOConfig.from_dict(written["yoeo"]) == config
    assert written["dataset_sha256"] == dataset.sha256()
    for stage in ("stage1", "stage2"):
        rows = list(csv.DictReader(open(tmp_path / f"{stage}_metrics.csv")))
        assert [int(float(r["step"])) for r in rows] == [3, 6, 9, 12]
        assert all(np.isfinite(float(v)) for r in rows for v in r.values())
    report = json.loads((tmp_path / "diagnostics.json").read_text())
    assert report["stage1"]["ensemble_mean"]["states"] == 200
    assert set(report["stage2"]["on_policy_min_q"]) >= {"correlation", "bias", "rmse"}
    assert report["stage2"]["actor"]["states"] == 200 and 0 <= report["stage2"]["actor"]["saturated_fraction"] <= 1
    assert (tmp_path / "diagnostics.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    obs, _ = env.reset(seed=3)
    actor = ActorPolicy.from_pretrained(tmp_path / "checkpoint")
    assert actor.env_id == "Hopper-v5"
    expected = ActorPolicy(result.learner, metadata=actor.metadata)(obs)
    np.testing.assert_array_equal(actor(obs), expected)
    assert env.action_space.contains(actor(obs))
    nonparametric = NonParametricPolicy.from_pretrained(tmp_path / "checkpoint", dataset=dataset)
    assert nonparametric(obs).shape == (3,)


def test_training_refuses_actions_outside_the_action_space():
    dataset = contextual_bandit_dataset(num_samples=20)
    narrow = gym.spaces.Box(-0.5, 0.5, (1,), np.float32)
    with pytest.raises(ValueError, match="outside the action bounds"):
        train(dataset, tiny_config(1), device="cpu", progress=False, action_space=narrow)


def test_stage_steps_run_with_the_configured_cuda_matmul_precision_and_restore_it():
    """``tf32`` holds while a stage's steps (and its capture) run; the caller's setting comes back afterwards."""
    from yoeo_policies.trainer import MetricsLog, StageRunner

    seen = []

    def step():
        seen.append(torch.backends.cuda.matmul.allow_tf32)
        return {"loss": torch.zeros(())}

    before = torch.backends.cuda.matmul.allow_tf32
    for tf32 in (True, False):
        config = YOEOConfig(tf32=tf32, capture="none", log_interval=2)
        runner = StageRunner("stage1", step, 3, config, torch.device("cpu"), MetricsLog(None))
        assert runner.advance()
        assert seen[-3:] == [tf32] * 3
        assert torch.backends.cuda.matmul.allow_tf32 == before
    assert YOEOConfig().tf32 and BCConfig().tf32


def test_actor_diagnostics_count_saturated_action_components_and_compare_with_the_data():
    from yoeo_policies.diagnostics import actor_diagnostics
    from yoeo_policies.nn.action_value import ActionValueEnsemble

    proposed = torch.tensor([[1.0, 0.5], [-0.995, 0.0]])
    data = torch.tensor([[0.0, 0.999], [0.0, 0.2]])
    obs = torch.zeros(2, 3)
    q = ActionValueEnsemble(3, 2, ensemble_size=2, hidden=(8,))
    report = actor_diagnostics(lambda states: proposed[: states.shape[0]], q, obs, data)
    assert report["saturated_fraction"] == pytest.approx(0.5)  # 1.0 and -0.995 of four components
    assert report["data_saturated_fraction"] == pytest.approx(0.25)
    assert report["mean_abs_action_minus_data"] == pytest.approx(float((proposed - data).abs().mean()))
    expected = (q.min_members(obs, proposed) - q.min_members(obs, data)).mean()
    assert report["mean_min_q_actor_minus_data"] == pytest.approx(float(expected))


def test_the_trainer_compiles_the_losses_with_the_configured_autotuning(monkeypatch, tmp_path):
    from yoeo_policies.algorithm import YOEOLearner
    from yoeo_policies.cli import build_parser, _config_from_args

    calls: list[tuple[str, object]] = []
    monkeypatch.setattr(YOEOLearner, "compile_losses",
                        lambda self, autotune="off", inductor_options=None: calls.append((autotune, inductor_options)))
    options = {"test_configs.force_filter_reduction_configs": True}
    config = tiny_config(4, compile_losses=True, compile_autotune="gemm", compile_inductor_options=options)
    train(contextual_bandit_dataset(num_samples=200, seed=0), config, device="cpu", progress=False,
          out_dir=tmp_path / "run")
    assert calls == [("gemm", options)]
    recorded = json.loads((tmp_path / "run" / "train_config.json").read_text())["yoeo"]
    assert recorded["compile_autotune"] == "gemm" and recorded["compile_inductor_options"] == options
    args = build_parser().parse_args(["train", "--dataset", "synthetic:hopper", "--out", str(tmp_path / "x"),
                                      "--compile-autotune", "full"])
    assert _config_from_args(args, "synthetic:hopper").compile_autotune == "full"
    from yoeo_policies.cli import _check_train_options

    bc_args = build_parser().parse_args(["train", "--algorithm", "bc", "--dataset", "synthetic:hopper", "--out",
                                         str(tmp_path / "bc"), "--compile-autotune", "gemm"])
    with pytest.raises(ValueError, match="--compile-autotune applies only to --algorithm yoeo"):
        _check_train_options(bc_args)
    with pytest.raises(ValueError, match="compile_autotune"):
        YOEOConfig(compile_autotune="on")  # type: ignore[arg-type]
    assert YOEOConfig().compile_autotune == "table"  # the shipped gemm table where one fits the GPU


def test_train_options_choose_how_the_steps_run(tmp_path):
    from yoeo_policies.cli import _check_train_options, _config_from_args, build_parser

    def parsed(*options: str, algorithm: str = "yoeo"):
        return build_parser().parse_args(["train", "--algorithm", algorithm, "--dataset", "synthetic:hopper",
                                          "--out", str(tmp_path / "x"), *options])

    assert _config_from_args(parsed(), "synthetic:hopper").compile_losses == "auto"
    off = _config_from_args(parsed("--compile-losses", "off", "--capture", "none"), "synthetic:hopper")
    assert off.compile_losses is False and off.capture == "none"
    on = _config_from_args(parsed("--compile-losses", "on", "--capture", "cuda-graph"), "synthetic:hopper")
    assert on.compile_losses is True and on.capture == "cuda-graph"
    with pytest.raises(ValueError, match="--compile-losses, --capture apply only to --algorithm yoeo"):
        _check_train_options(parsed("--compile-losses", "on", "--capture", "none", algorithm="bc"))


def test_the_run_records_the_gemm_table_it_compiles_with(monkeypatch, tmp_path):
    from yoeo_policies import gemm_table
    from yoeo_policies.algorithm import YOEOLearner

    entries = {"k+bmm": [{"template_id": "triton::bmm", "BLOCK_M": 64}]}
    table = gemm_table.write_table({"format": gemm_table.TABLE_FORMAT, "capability": "sm90", "torch": "2.11.0",
                                    "entries": entries, "entries_sha256": gemm_table.entries_sha256(entries)},
                                   tmp_path / "tables" / "sm90.json")
    monkeypatch.setattr(YOEOLearner, "compile_losses", lambda self, autotune="off", inductor_options=None: None)
    monkeypatch.setattr(gemm_table, "find_table", lambda device: table)
    records = {}
    for mode in ("table", "off"):
        train(contextual_bandit_dataset(num_samples=200, seed=0),
              tiny_config(2, compile_losses=True, compile_autotune=mode), device="cpu", progress=False,
              out_dir=tmp_path / mode)
        records[mode] = json.loads((tmp_path / mode / "train_config.json").read_text())["gemm_table"]
    assert records["table"] == {"file": "sm90.json", "capability": "sm90", "torch": "2.11.0",
                                "entries_sha256": gemm_table.entries_sha256(entries), "complete": None}
    assert records["off"] is None


def test_a_runs_training_generator_depends_on_its_seed_only_and_is_not_the_default_stream():
    cpu = torch.device("cpu")
    first = torch.rand(16, generator=training_generator(3, cpu))
    assert torch.equal(first, torch.rand(16, generator=training_generator(3, cpu)))
    assert not torch.equal(first, torch.rand(16, generator=training_generator(4, cpu)))
    seed_everything(3)
    assert not torch.equal(first, torch.rand(16))
