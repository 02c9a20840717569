"""The training-step profile's row bookkeeping: Inductor options per row, and rows compared across processes."""

from __future__ import annotations

import argparse
import sys

import pytest

from bench_support import BENCH_DIR, load_bench_script


@pytest.fixture(scope="module")
def profile_step():
    sys.path.insert(0, str(BENCH_DIR))  # profile_training_step imports bench_training
    try:
        yield load_bench_script("profile_training_step")
    finally:
        sys.path.remove(str(BENCH_DIR))


def test_inductor_options_parse_as_checked_literals(profile_step):
    parse = profile_step.parse_inductor_options
    assert parse("default") == {}
    assert parse("triton.persistent_reductions=False, coordinate_descent_tuning=True") == {
        "triton.persistent_reductions": False, "coordinate_descent_tuning": True}
    assert profile_step.options_label(parse("triton.persistent_reductions=False")) == "triton.persistent_reductions=False"
    assert profile_step.options_label({}) == "default"
    with pytest.raises(argparse.ArgumentTypeError, match="NAME=VALUE"):
        parse("triton.persistent_reductions")
    with pytest.raises(argparse.ArgumentTypeError, match="no config value 'no_such_option'"):
        parse("no_such_option=1")
    with pytest.raises(argparse.ArgumentTypeError, match="takes a bool"):
        parse("triton.persistent_reductions=maybe")


def test_variants_cross_every_switch_into_one_learner_each(profile_step):
    args = argparse.Namespace(autotune=["table"], tf32=["on"], blas=["default"], weight_grad_splits=["auto", 1],
                              split_max_fan_in=[0, 16], inductor_options=[{}, {"x": True}],
                              soft_bound=["logsumexp", "pointwise"])
    variants = profile_step.profile_variants(args)
    assert all(len(v) == 7 for v in variants)
    assert len(variants) == (2 + 1) * 2 * 2  # splits "auto" with two fan-ins, splits 1 with none
    assert ("on", "table", "default", 1, 0, {"x": True}, "pointwise") in variants
    assert not [v for v in variants if v[3] == 1 and v[4] != 0]


def test_reduction_time_counts_only_triton_reduction_kernels(profile_step):
    kernels = [("triton_per_fused_add_cat_div_logsumexp_11", 10.6, 1), ("triton_tem_fused_bmm_4", 23.9, 1),
               ("triton_red_fused_sum_9", 6.4, 1), ("void cutlass::Kernel2<...>", 13.0, 1),
               ("triton_poi_fused_add_logsumexp_mean", 1.1, 1)]
    assert profile_step.reduction_us(kernels) == pytest.approx(17.0)


def test_pointwise_soft_bound_gives_the_log_sum_exp_and_its_gradient(profile_step):
    import torch

    from yoeo_policies.algorithm import soft_upper_bound

    generator = torch.Generator().manual_seed(0)
    bound = (torch.randn(5, 100, generator=generator) * 30).requires_grad_()
    q_values = (torch.randn(5, 100, 10, generator=generator) * 30 + 40).requires_grad_()
    for temperature in (1.0, 0.5):
        expected = soft_upper_bound(bound, q_values, temperature)
        got = profile_step.pointwise_soft_upper_bound(bound, q_values, temperature)
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-4)
        grads = torch.autograd.grad(expected.sum(), (bound, q_values))
        torch.testing.assert_close(torch.autograd.grad(got.sum(), (bound, q_values)), grads)
    assert float(q_values.detach().max()) > 100  # exp(Q) alone would overflow float32: the shift is doing its work


def test_soft_bound_variant_reaches_the_stage2_loss_and_is_restored(profile_step):
    import torch

    from yoeo_policies import algorithm
    from yoeo_policies.config import YOEOConfig
    from yoeo_policies.data import contextual_bandit_dataset
    from yoeo_policies.data.nstep import NStepSampler

    calls = []
    pointwise = profile_step.SOFT_BOUNDS["pointwise"]
    original = algorithm.soft_upper_bound
    learner = algorithm.YOEOLearner(2, 1, YOEOConfig(n_step=1))
    learner.make_optimizers()
    batch = NStepSampler(contextual_bandit_dataset(200), n=1).sample(16, 5)
    profile_step.SOFT_BOUNDS["pointwise"] = lambda *a: calls.append(1) or pointwise(*a)
    try:
        with profile_step.soft_bound("pointwise"):
            learner.action_value_step(batch)
        assert algorithm.soft_upper_bound is original
        assert len(calls) == 2  # the actor-action and the uniform-action terms
    finally:
        profile_step.SOFT_BOUNDS["pointwise"] = pointwise
    assert torch.isfinite(learner.q.net.layers[0].weight).all()


def test_processes_are_compared_row_by_row():
    procs = load_bench_script("profile_processes")

    def row(stage, wall, reductions, options="default"):
        return {"stage": stage, "gathers": "compiled", "tf32": "on", "autotune": "table", "blas": "default",
                "splits": "auto", "inductor_options": options, "wall_ms": wall, "reduction_us": reductions}

    runs = [[row("stage 1", 0.283, 9.0), row("stage 2", 0.298, 20.0)],
            [row("stage 1", 0.285, 9.1), row("stage 2", 0.311, 31.5), row("stage 2", 0.300, 21.0, "x=1")],
            [row("stage 1", 0.284, 9.0), row("stage 2", 0.309, 31.0)]]
    combined = procs.combine_processes(runs)
    assert [(e["stage"], e["inductor_options"]) for e in combined] == [
        ("stage 1", "default"), ("stage 2", "default"), ("stage 2", "x=1")]
    stage2 = combined[1]
    assert stage2["wall_ms"] == [0.298, 0.311, 0.309] and stage2["processes"] == [0, 1, 2]
    assert (stage2["wall_ms_min"], stage2["wall_ms_median"], stage2["wall_ms_max"]) == (0.298, 0.309, 0.311)
    assert stage2["reduction_us_max"] == 31.5
    assert combined[2]["processes"] == [1]
    lines = procs.table(combined)
    assert lines[3].startswith("| stage 2 | compiled | table | auto | default | - | 3 | 0.298 / 0.311 / 0.309 | 0.309 | "
                               "0.013 |")
    assert lines[3].endswith("| 20.0 / 31.5 / 31.0 |")
