"""The training steps the trainer runs: the same updates as the learner's own steps, and stage 2's table of Y
levels built at the stage's start and on resume, kept out of the resume point and freed at the stage's end."""

from __future__ import annotations

import gc
import weakref

import pytest
import torch
from safetensors.torch import load_file

from yoeo_policies import YOEOConfig
from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.data import contextual_bandit_dataset
from yoeo_policies.data.nstep import NStepBatch, NStepSampler
from yoeo_policies.steps import ActionValueStep, ValueStep, gather_stage2_batch, training_step
from yoeo_policies.trainer import YOEORun

STEPS = 6


def tiny_config(value_members: int = 2, q_members: int = 2) -> YOEOConfig:
    config = YOEOConfig(n_step=1, batch_size=16, log_interval=3, diagnostics_states=32)
    config.value.hidden = config.action_value.hidden = config.actor.hidden = (16, 16)
    config.value.feature_dim = config.value.num_cosines = 8
    config.value.num_quantiles = config.value.num_target_quantiles = 4
    config.value.ensemble_size, config.action_value.ensemble_size = value_members, q_members
    config.action_value.num_action_samples = 3
    config.value.steps = config.action_value.steps = STEPS
    return config


@pytest.fixture(scope="module")
def bandit():
    return contextual_bandit_dataset(num_samples=200, seed=0)


def _learner(config: YOEOConfig) -> YOEOLearner:
    torch.manual_seed(0)
    return YOEOLearner(2, 1, config)


def _parameters(learner: YOEOLearner) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in learner.state_dict().items()}


def test_the_steps_make_the_learners_own_updates(bandit):
    config = tiny_config(value_members=3, q_members=2)
    sampler = NStepSampler(bandit, n=1)
    ours, direct = _learner(config), _learner(config)
    stage1 = training_step(ours, sampler, 16, "stage1")
    assert isinstance(stage1, ValueStep)
    for seed in range(3):
        torch.manual_seed(seed)
        got = stage1()
        torch.manual_seed(seed)
        assert torch.equal(got["value/loss"], direct.value_step(sampler.sample(16, 3))["value/loss"])
    stage2 = training_step(ours, sampler, 16, "stage2")
    assert isinstance(stage2, ActionValueStep) and stage2.value_levels.shape == (2, sampler.num_states, 3)
    for seed in range(3):
        torch.manual_seed(10 + seed)
        got = stage2()
        torch.manual_seed(10 + seed)
        expected = direct.action_value_step(sampler.sample(16, 2))
        assert got.keys() == expected.keys()
        for key in expected:
            torch.testing.assert_close(got[key], expected[key], rtol=1e-5, atol=1e-6, msg=key)
    ours_state, direct_state = _parameters(ours), _parameters(direct)
    for key in direct_state:
        torch.testing.assert_close(ours_state[key], direct_state[key], rtol=1e-5, atol=1e-6, msg=key)
    with pytest.raises(ValueError, match="unknown YOEO stage"):
        training_step(ours, sampler, 16, "stage3")


def test_stage2s_compiled_gathers_are_the_eager_gathers(bandit):
    config = tiny_config()
    sampler = NStepSampler(bandit, n=1)
    learner = _learner(config)
    assert training_step(learner, sampler, 16, "stage2")._gather is gather_stage2_batch
    step = training_step(learner, sampler, 16, "stage2", compile_gathers=True)
    assert step._gather is not gather_stage2_batch
    torch.manual_seed(3)
    indices = sampler.draw_indices(16, 2)
    assert indices.shape == (2, 16) and int(indices.max()) < sampler.num_states
    got_batch, got_levels = step._gather(sampler, step.value_levels, indices)
    want_batch, want_levels = gather_stage2_batch(sampler, step.value_levels, indices)
    assert torch.equal(got_levels, want_levels) and got_levels.shape == (2, 16, 3)
    for field in NStepBatch._fields:
        assert torch.equal(getattr(got_batch, field), getattr(want_batch, field)), field
    torch.manual_seed(3)
    assert torch.equal(sampler.sample(16, 2).indices, indices)


def test_stage2_builds_its_table_at_the_start_and_on_resume_keeps_it_out_of_the_resume_point_and_frees_it(
        bandit, tmp_path):
    out = tmp_path / "run"
    run = YOEORun(bandit, tiny_config(), out, device="cpu", progress=False)
    assert isinstance(run.runner.step_fn, ValueStep)
    run.advance(STEPS + 2)
    assert run.stage == "stage2" and run.steps_done == STEPS + 2
    step = run.runner.step_fn
    assert isinstance(step, ActionValueStep)
    assert torch.equal(step.value_levels, run.learner.stage2_value_levels(run.sampler))  # Y as stage 1 left it
    run.save_resume_point()
    saved = load_file(out / "resume" / "tensors.safetensors")
    assert all(tensor.shape != step.value_levels.shape for tensor in saved.values())

    resumed = YOEORun(bandit, None, out, device="cpu", progress=False, resume=True)
    assert resumed.stage == "stage2" and isinstance(resumed.runner.step_fn, ActionValueStep)
    assert torch.equal(resumed.runner.step_fn.value_levels, step.value_levels)
    table = weakref.ref(resumed.runner.step_fn.value_levels)
    assert resumed.advance() and resumed.done
    gc.collect()
    assert table() is None


def test_the_steps_draw_every_random_number_from_their_generator(bandit):
    config = tiny_config(value_members=3, q_members=2)
    sampler = NStepSampler(bandit, n=1)
    runs = {}
    for name, seed in (("a", 5), ("again", 5), ("other", 6)):
        learner = _learner(config)
        generator = torch.Generator().manual_seed(seed)
        default_before = torch.get_rng_state()
        for stage in ("stage1", "stage2"):
            step = training_step(learner, sampler, 16, stage, generator=generator)
            for _ in range(3):
                step()
        assert torch.equal(torch.get_rng_state(), default_before), "a step drew from torch's default generator"
        runs[name] = _parameters(learner)
    for key in runs["a"]:
        assert torch.equal(runs["a"][key], runs["again"][key]), key
    assert any(not torch.equal(runs["a"][k], runs["other"][k]) for k in runs["a"] if k.startswith(("q.", "actor.")))


def test_the_learner_draws_the_losses_random_numbers_in_the_shapes_they_use():
    config = tiny_config(value_members=3, q_members=2)
    learner = _learner(config)
    taus, next_taus = learner.draw_value_fractions(3, 16, torch.device("cpu"), torch.Generator().manual_seed(0))
    assert taus.shape == next_taus.shape == (3, 16, 4) and 0 <= float(taus.min()) and float(taus.max()) < 1
    draws = learner.draw_action_samples(2, 16, torch.device("cpu"), torch.Generator().manual_seed(0))
    assert draws.noise.shape == draws.uniform.shape == (2, 16, 3, 1)
    config.action_value.use_uniform_regularizer = False
    assert learner.draw_action_samples(2, 16, torch.device("cpu")).uniform is None
    config.action_value.regularizer_weight = 0.0
    assert learner.draw_action_samples(2, 16, torch.device("cpu")) == (None, None)
