"""The split weight gradient of the ensembles' layers: the same gradients, summed in another order."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.config import YOEOConfig
from yoeo_policies.data.nstep import NStepSampler
from yoeo_policies.nn import EnsembleMLP, set_weight_grad_splits, weight_grad_splits_for


def test_splits_are_divisors_that_leave_enough_rows() -> None:
    assert weight_grad_splits_for(1600, 8) == 8  # 200 rows each
    assert weight_grad_splits_for(2100, 8) == 7  # 8 does not divide 2100
    assert weight_grad_splits_for(100, 8) == 1  # too few rows to split
    assert weight_grad_splits_for(1600, 1) == 1
    assert weight_grad_splits_for(257, 8) == 1  # prime


@pytest.mark.parametrize("rows", [1600, 2100, 100])
def test_split_weight_gradients_equal_the_plain_ones(rows: int) -> None:
    torch.manual_seed(0)
    plain = EnsembleMLP(3, 14, (32, 32), 1, "swish").double()
    split = EnsembleMLP(3, 14, (32, 32), 1, "swish").double()
    split.load_state_dict(plain.state_dict())
    set_weight_grad_splits(split, 8)
    x = torch.randn(3, rows, 14, dtype=torch.float64)
    outputs = []
    for net in (plain, split):
        inputs = x.clone().requires_grad_(True)
        out = net(inputs)
        (out.square().sum() + out.sum()).backward()
        outputs.append((out.detach(), inputs.grad, [p.grad for p in net.parameters()]))
    torch.testing.assert_close(outputs[1][0], outputs[0][0], rtol=0, atol=0)  # the forward is the same matmul
    torch.testing.assert_close(outputs[1][1], outputs[0][1], rtol=1e-12, atol=1e-12)
    for split_grad, plain_grad in zip(outputs[1][2], outputs[0][2]):
        torch.testing.assert_close(split_grad, plain_grad, rtol=1e-10, atol=1e-10)
    assert all(layer.weight_grad_splits == 8 for layer in split.layers)


def test_a_learner_with_split_weight_gradients_makes_the_same_updates() -> None:
    from yoeo_policies.data import contextual_bandit_dataset

    sampler = NStepSampler(contextual_bandit_dataset(500), n=1)
    finals = []
    for splits in (1, 4):
        torch.manual_seed(0)
        learner = YOEOLearner(2, 1, YOEOConfig(n_step=1, weight_grad_splits=splits))
        learner.make_optimizers()
        torch.manual_seed(1)
        losses = [float(learner.value_step(sampler.sample(64, 5))["value/loss"]) for _ in range(3)]
        losses += [float(learner.action_value_step(sampler.sample(64, 5))["q/loss"]) for _ in range(3)]
        finals.append((losses, learner.value.head.layers[1].weight.detach().clone(),
                       learner.q.net.layers[1].weight.detach().clone()))
    assert learner.value.head.layers[1].weight_grad_splits == 4
    np.testing.assert_allclose(finals[1][0], finals[0][0], rtol=1e-5)
    for split, plain in zip(finals[1][1:], finals[0][1:]):
        torch.testing.assert_close(split, plain, rtol=1e-4, atol=1e-5)  # float32 sums in another order


def test_bad_split_counts_are_refused() -> None:
    with pytest.raises(ValueError, match="weight_grad_splits must be 'auto' or an integer >= 1"):
        YOEOConfig(weight_grad_splits=0)
    with pytest.raises(ValueError, match="weight_grad_splits must be 'auto' or an integer >= 1"):
        YOEOConfig(weight_grad_splits="cuda")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="weight_grad_splits must be an integer >= 1"):
        set_weight_grad_splits(EnsembleMLP(1, 2, (4,), 1), 2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="weight_grad_split_max_fan_in must be an integer >= 1"):
        YOEOConfig(weight_grad_split_max_fan_in=0)
    with pytest.raises(ValueError, match="weight_grad_split_max_fan_in must be an integer >= 1"):
        set_weight_grad_splits(EnsembleMLP(1, 2, (4,), 1), 2, max_fan_in=True)  # type: ignore[arg-type]


def test_a_fan_in_limit_splits_only_the_narrow_layers_and_keeps_the_gradients() -> None:
    torch.manual_seed(0)
    plain = EnsembleMLP(3, 14, (32, 32), 1, "swish").double()
    split = EnsembleMLP(3, 14, (32, 32), 1, "swish").double()
    split.load_state_dict(plain.state_dict())
    set_weight_grad_splits(split, 7, max_fan_in=16)
    assert [layer.weight_grad_splits for layer in split.layers] == [7, 1, 1]  # only the 14-input first layer
    x = torch.randn(3, 2100, 14, dtype=torch.float64)
    for net in (plain, split):
        net(x).square().sum().backward()
    for split_param, plain_param in zip(split.parameters(), plain.parameters()):
        torch.testing.assert_close(split_param.grad, plain_param.grad, rtol=1e-10, atol=1e-10)
    learner = YOEOLearner(11, 3, YOEOConfig(weight_grad_splits=4, weight_grad_split_max_fan_in=16))
    assert learner.q.net.layers[0].weight_grad_splits == 4 and learner.q.net.layers[1].weight_grad_splits == 1
    assert learner.actor.net.layers[0].weight_grad_splits == 4


def test_auto_splits_resolve_per_device_when_the_optimisers_are_made(monkeypatch) -> None:
    from yoeo_policies.config import CUDA_WEIGHT_GRAD_SPLITS

    auto = YOEOConfig()
    assert auto.weight_grad_splits == "auto" and CUDA_WEIGHT_GRAD_SPLITS == 3
    assert auto.weight_grad_splits_on(torch.device("cuda", 0)) == 3 and auto.weight_grad_splits_on("cuda") == 3
    assert YOEOConfig(compile_losses=False).weight_grad_splits_on("cuda") == 1  # eager CUDA steps: not measured
    assert auto.weight_grad_splits_on(torch.device("cpu")) == 1 and auto.weight_grad_splits_on(None) == 1
    assert YOEOConfig(weight_grad_splits=2).weight_grad_splits_on("cpu") == 2
    learner = YOEOLearner(11, 3, auto)
    learner.make_optimizers()
    assert {layer.weight_grad_splits for layer in learner.modules() if hasattr(layer, "weight_grad_splits")} == {1}
    # make_optimizers resolves for the parameters' device: what the config gives there reaches every layer
    seen = []
    monkeypatch.setattr(YOEOConfig, "weight_grad_splits_on", lambda self, device: seen.append(device) or 5)
    learner.make_optimizers()
    assert seen == [torch.device("cpu")]
    assert {layer.weight_grad_splits for layer in learner.modules() if hasattr(layer, "weight_grad_splits")} == {5}
