"""CUDA-graph capture of the training step (runs only where CUDA is available)."""

from __future__ import annotations

import pytest
import torch

from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.capture import CapturedStep, register_with_graph, should_capture
from yoeo_policies.config import YOEOConfig
from yoeo_policies.data import contextual_bandit_dataset
from yoeo_policies.data.nstep import NStepSampler

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (none on this machine)")


def test_capture_setting_resolves_per_device():
    assert should_capture("auto", torch.device("cpu")) is False
    assert should_capture("none", torch.device("cuda")) is False
    with pytest.raises(ValueError, match="needs a CUDA device"):
        should_capture("cuda-graph", torch.device("cpu"))


def test_eager_step_runs_every_call():
    calls = []
    step = CapturedStep(lambda: calls.append(1) or {"x": torch.zeros(())}, capture=False)
    step()
    step()
    assert len(calls) == 2 and step.steps_done == 0


@cuda
def test_captured_steps_update_parameters_and_resample_batches():
    device = torch.device("cuda")
    sampler = NStepSampler(contextual_bandit_dataset(500), n=1, device=device)
    learner = YOEOLearner(2, 1, YOEOConfig(n_step=1)).to(device)
    learner.make_optimizers(capturable=True)
    stage1 = CapturedStep(lambda: learner.value_step(sampler.sample(100, 5)), capture=True)
    losses = []
    before = learner.value.head.layers[-1].weight.detach().clone()
    for _ in range(200):
        losses.append(float(stage1()["value/loss"]))
    assert len(set(losses[:10])) == 10  # fresh batches and taus each replay
    assert sum(losses[-20:]) < sum(losses[:20])
    assert not torch.equal(before, learner.value.head.layers[-1].weight)
    stage2 = CapturedStep(lambda: learner.action_value_step(sampler.sample(100, 5)), capture=True)
    actor_before = learner.actor.net.layers[0].weight.detach().clone()
    td = [float(stage2()["q/td_loss"]) for _ in range(200)]
    assert all(torch.isfinite(torch.tensor(td)))
    assert not torch.equal(actor_before, learner.actor.net.layers[0].weight)


def test_only_a_cuda_generator_is_registered_with_a_graph():
    with pytest.raises(ValueError, match="only a CUDA generator"):
        register_with_graph(object(), torch.Generator())  # type: ignore[arg-type]


@cuda
def test_a_captured_step_draws_from_its_registered_generator_as_the_eager_step_does():
    def drawing_step(generator):
        return lambda: {"u": torch.rand(8, device="cuda", generator=generator)}

    torch.cuda.manual_seed(0)
    ours = torch.Generator(device="cuda").manual_seed(3)
    default_before = torch.cuda.get_rng_state()
    step = CapturedStep(drawing_step(ours), capture=True, generators=(ours,))
    replays = [step()["u"].clone() for _ in range(3)]
    eager_generator = torch.Generator(device="cuda").manual_seed(3)
    eager = [drawing_step(eager_generator)()["u"] for _ in range(step.steps_done + 3)]
    for got, expected in zip(replays, eager[step.steps_done:]):
        assert torch.equal(got, expected)
    assert torch.equal(torch.cuda.get_rng_state(), default_before)
