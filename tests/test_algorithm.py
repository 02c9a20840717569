"""The YOEO update math: losses by hand, batched ensembles, and what each stage must learn."""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest
import torch

from yoeo_policies.algorithm import YOEOLearner, lookup_value_levels, quantile_huber_loss, soft_upper_bound
from yoeo_policies.config import CPU_COMPILE_MIN_STEPS, YOEOConfig
from yoeo_policies.data.episodes import Episode, EpisodeDataset
from yoeo_policies.data.nstep import NStepSampler
from yoeo_policies.nn import EnsembleMLP


def small_config(**overrides) -> YOEOConfig:
    config = YOEOConfig(**overrides)
    config.value.hidden = (64, 64)
    config.action_value.hidden = (64, 64)
    config.actor.hidden = (64, 64)
    return config


def test_quantile_huber_loss_by_hand():
    taus = torch.tensor([[[0.3]]])
    # delta = +2 (target above): weight tau = 0.3, Huber(2) = 2 - 0.5 = 1.5
    above = quantile_huber_loss(torch.tensor([[[0.0]]]), torch.tensor([[[2.0]]]), taus, kappa=1.0)
    assert above.item() == pytest.approx(0.3 * 1.5)
    # delta = -0.5 (target below): weight 1 - tau = 0.7, Huber(-0.5) = 0.125
    below = quantile_huber_loss(torch.tensor([[[0.0]]]), torch.tensor([[[-0.5]]]), taus, kappa=1.0)
    assert below.item() == pytest.approx(0.7 * 0.125)
    # sum over prediction levels, mean over target samples
    both = quantile_huber_loss(torch.tensor([[[0.0, 0.0]]]), torch.tensor([[[2.0, -0.5]]]),
                               torch.tensor([[[0.3, 0.3]]]), kappa=1.0)
    assert both.item() == pytest.approx(2 * (0.3 * 1.5 + 0.7 * 0.125) / 2)


def test_soft_upper_bound_is_the_papers_log_sum_exp():
    bound = torch.tensor([[1.0]])
    q = torch.tensor([[[0.5, -1.0, 2.0]]])
    expected = math.log(math.exp(1.0) + math.exp(0.5) + math.exp(-1.0) + math.exp(2.0))
    assert soft_upper_bound(bound, q, 1.0).item() == pytest.approx(expected, rel=1e-6)


def test_ensemble_members_are_independent_networks():
    torch.manual_seed(0)
    net = EnsembleMLP(3, 4, (8,), 2, "swish")
    x = torch.randn(3, 5, 4)
    out = net(x)
    for e in range(3):
        h = torch.nn.functional.silu(x[e] @ net.layers[0].weight[e] + net.layers[0].bias[e])
        manual = h @ net.layers[1].weight[e] + net.layers[1].bias[e]
        torch.testing.assert_close(out[e], manual)
    out[1].sum().backward()
    assert net.layers[0].weight.grad[0].abs().sum() == 0
    assert net.layers[0].weight.grad[2].abs().sum() == 0
    assert net.layers[0].weight.grad[1].abs().sum() > 0


def binomial_chain(episodes: int = 400, length: int = 3, seed: int = 0) -> EpisodeDataset:
    """State = one-hot time step, reward ~ Bernoulli(0.5), terminal after ``length`` steps."""
    rng = np.random.default_rng(seed)
    eye = np.eye(length + 1, dtype=np.float32)
    eps = []
    for _ in range(episodes):
        done = np.zeros(length, bool)
        done[-1] = True
        eps.append(Episode(eye, np.zeros((length, 1), np.float32), 10.0 * rng.integers(0, 2, length).astype(np.float32),
                           done, np.zeros(length, bool)))
    return EpisodeDataset(eps, dataset_id="binomial-chain")


def test_value_distribution_recovers_binomial_return_quantiles():
    """From t=0 the return is 10 x Binomial(3, 1/2): quantiles 0 / 10 / 20 / 30 at tau 0.06 / 0.3 / 0.7 / 0.94.

    Rewards are 0 or 10 so that the Huber region (kappa = 1) is small against the gaps between atoms; learning goes
    through one-step distributional TD (n = 1), so the test fails if bootstrapping from the target is wrong.
    """
    torch.manual_seed(0)
    config = small_config(n_step=1, gamma=1.0)
    config.value.ensemble_size = 2
    config.value.lr = 1e-3
    sampler = NStepSampler(binomial_chain(), n=1, gamma=1.0)
    learner = YOEOLearner(4, 1, config)
    for _ in range(2000):
        learner.value_step(sampler.sample(64, 2))
    start = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    for tau, expected in ((0.06, 0.0), (0.3, 10.0), (0.7, 20.0), (0.94, 30.0)):
        got = learner.value.quantile(start, tau).squeeze(1)
        assert torch.all((got - expected).abs() < 2.5), (tau, got)
    # the last state before the terminal: one reward of 0 or 10
    last = torch.tensor([[0.0, 0.0, 1.0, 0.0]])
    assert torch.all(learner.value.quantile(last, 0.25).abs() < 1.5)
    assert torch.all((learner.value.quantile(last, 0.75) - 10).abs() < 1.5)


def linear_bandit(samples: int = 2000, seed: int = 0) -> EpisodeDataset:
    """One-step terminal episodes, a constant state s = 1, data actions in [-0.3, 0.3] and reward = 10 x action.

    An unregularised Q extrapolates the slope to out-of-data actions (Q(0.9) ~ 9 > max data return 3).
    """
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(samples):
        a = rng.uniform(-0.3, 0.3)
        eps.append(Episode(np.ones((2, 1), np.float32), np.array([[a]], np.float32), np.array([10 * a], np.float32),
                           np.array([True]), np.array([False])))
    return EpisodeDataset(eps, dataset_id="linear-bandit")


@functools.lru_cache(maxsize=None)
def train_bandit_q(regularizer_weight: float) -> YOEOLearner:
    torch.manual_seed(0)
    config = small_config(n_step=1)
    config.value.ensemble_size = config.action_value.ensemble_size = 2
    config.value.lr = 1e-3
    config.action_value.regularizer_weight = regularizer_weight
    sampler = NStepSampler(linear_bandit(), n=1)
    learner = YOEOLearner(1, 1, config)
    for _ in range(800):
        learner.value_step(sampler.sample(100, 2))
    for _ in range(1000):
        learner.action_value_step(sampler.sample(100, 2))
    return learner


def test_regulariser_keeps_out_of_data_q_below_the_y_bound_and_data_q_on_target():
    state = torch.ones(1, 1)
    ood = torch.tensor([[0.9]])
    plain = train_bandit_q(0.0)
    pessimistic = train_bandit_q(0.1)  # the paper's lambda
    bound = pessimistic.value.quantile(state, 0.9)  # the 0.9 quantile of U(-3, 3) is 2.4
    assert torch.all((bound > 1.5) & (bound < 2.8)), bound  # Huber smoothing pulls it in a little
    # without R, Q generalises the slope past the data: the failure the regulariser exists for
    assert plain.q.min_members(state, ood).item() > 4.0
    assert pessimistic.q.min_members(state, ood).item() < bound.min().item()
    # on data actions Q stays near the supervised target r = 10 a
    for a in (-0.2, 0.0, 0.2):
        q = pessimistic.q.all_members(state, torch.tensor([[a]]))
        assert torch.all((q - 10 * a).abs() < 0.5), (a, q)


def test_actor_climbs_min_ensemble_q():
    learner = train_bandit_q(0.1)
    action = learner.actor(torch.ones(1, 1)).item()
    # the best in-support action is the top of the data range; the actor must not run off to the box edge
    assert 0.1 < action < 0.5


def test_config_rejects_unknown_and_inconsistent_fields():
    with pytest.raises(ValueError, match="unknown ValueConfig field"):
        YOEOConfig.from_dict({"value": {"ensemble": 3}})
    with pytest.raises(ValueError, match="paired with Y_e"):
        YOEOConfig.from_dict({"value": {"ensemble_size": 3}, "action_value": {"ensemble_size": 5}})
    assert YOEOConfig.for_dataset("hopper-medium-expert-v2").action_value.regularizer_weight == 1.0
    assert YOEOConfig.for_dataset("hopper-medium-v2").action_value.regularizer_weight == 0.1
    config = YOEOConfig()
    assert YOEOConfig.from_dict(config.to_dict()) == config


@pytest.mark.slow
def test_compile_losses_refuses_an_unknown_autotune_mode():
    learner = YOEOLearner(2, 1, YOEOConfig())
    with pytest.raises(ValueError, match="'off', 'table', 'gemm' or 'full'"):
        learner.compile_losses(autotune="on")


def test_compile_losses_refuses_unknown_or_clashing_inductor_options():
    learner = YOEOLearner(2, 1, YOEOConfig())
    with pytest.raises(ValueError, match="no config value 'triton.no_such_option'"):
        learner.compile_losses(inductor_options={"triton.no_such_option": True})
    with pytest.raises(ValueError, match="triton.persistent_reductions takes a bool"):
        learner.compile_losses(inductor_options={"triton.persistent_reductions": 0})
    with pytest.raises(ValueError, match="may not set fallback_random"):
        learner.compile_losses(inductor_options={"fallback_random": False})
    with pytest.raises(ValueError, match="may not set max_autotune_gemm"):
        learner.compile_losses(autotune="gemm", inductor_options={"max_autotune_gemm": False})
    assert learner.action_value_loss.__func__ is YOEOLearner.action_value_loss  # nothing was compiled


@pytest.mark.parametrize("options, message", [
    ({"triton.no_such_option": True}, "compile_inductor_options: Inductor has no config value 'triton.no_such_option'"),
    ({"triton.persistent_reductions": 0}, "triton.persistent_reductions takes a bool"),
    ({"lookup_table.table": {}}, "compile_inductor_options may not set lookup_table.table: .*autotune='table'"),
    (["fallback_random"], "compile_inductor_options must map Inductor config names to values"),
])
def test_config_refuses_inductor_options_the_compilation_could_not_take(options, message):
    with pytest.raises(ValueError, match=message):
        YOEOConfig(compile_inductor_options=options)  # type: ignore[arg-type]


@pytest.mark.parametrize("autotune", ["off", "gemm", "full", "table"])
def test_the_names_refused_per_autotune_mode_are_those_compile_losses_sets(monkeypatch, autotune):
    import yoeo_policies.algorithm as algorithm
    from yoeo_policies import gemm_table
    from yoeo_policies.config import COMPILE_OPTIONS_SET_BY_AUTOTUNE

    seen = []
    monkeypatch.setattr(algorithm, "_compile_with_backward", lambda fn, options: seen.append(set(options)) or fn)
    monkeypatch.setattr(gemm_table, "table_for_compile", lambda device, mode: None)
    YOEOLearner(2, 1, YOEOConfig()).compile_losses(autotune=autotune)
    expected = seen[0] | (set(gemm_table.table_compile_options({})) if autotune == "table" else set())
    assert COMPILE_OPTIONS_SET_BY_AUTOTUNE[autotune] == expected


def test_config_keeps_its_inductor_options_through_json():
    config = YOEOConfig(compile_inductor_options={"test_configs.force_filter_reduction_configs": True})
    again = YOEOConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config and again.compile_inductor_options == config.compile_inductor_options
    assert YOEOConfig().compile_inductor_options == {}


def test_compile_losses_passes_inductor_options_to_its_compilations(monkeypatch):
    """The options reach every ``torch.compile`` of the losses, beside the method's own."""
    import yoeo_policies.algorithm as algorithm

    seen = []
    monkeypatch.setattr(algorithm, "_compile_with_backward", lambda fn, options: seen.append(dict(options)) or fn)
    YOEOLearner(2, 1, YOEOConfig()).compile_losses(inductor_options={"triton.persistent_reductions": False})
    assert len(seen) == 3
    assert all(o == {"fallback_random": True, "triton.persistent_reductions": False} for o in seen)


def _bandit_updates(prepare, steps: int) -> tuple[list[float], YOEOLearner]:
    """A learner seeded alike each time, ``prepare(learner)`` (its optimisers), then ``steps`` stage-1 and
    ``steps`` stage-2 updates on one contextual bandit's batches; returns their logged losses and the learner."""
    from yoeo_policies.data import contextual_bandit_dataset

    sampler = NStepSampler(contextual_bandit_dataset(500), n=1)
    torch.manual_seed(0)
    learner = YOEOLearner(2, 1, YOEOConfig(n_step=1))
    prepare(learner)
    torch.manual_seed(1)
    losses = [float(learner.value_step(sampler.sample(64, 5))["value/loss"]) for _ in range(steps)]
    losses += [float(learner.action_value_step(sampler.sample(64, 5))["q/loss"]) for _ in range(steps)]
    return losses, learner


def test_compiled_losses_give_the_eager_updates():
    """``compile_losses`` (losses, optimiser steps and EMA) fuses kernels but must not change a single update."""
    def compiled(learner):
        learner.make_optimizers()
        learner.compile_losses()

    runs = []
    for prepare in (YOEOLearner.make_optimizers, compiled):
        values, learner = _bandit_updates(prepare, 3)
        runs.append((values, [learner.actor.net.layers[0].weight.detach().clone(),
                              learner.q.net.layers[1].weight.detach().clone(),
                              learner.value_target.head.layers[1].weight.detach().clone()]))
    np.testing.assert_allclose(runs[1][0], runs[0][0], rtol=1e-5)
    for compiled_weight, eager in zip(runs[1][1], runs[0][1]):
        # Adam divides by sqrt(v): a gradient near zero turns float reordering into up to 1e-6 of weight
        torch.testing.assert_close(compiled_weight, eager, rtol=1e-5, atol=1e-5)
    assert runs[0][1][0].abs().sum() > 0


def test_the_capturable_optimisers_of_eager_cuda_steps_give_the_default_updates():
    """The eager CUDA path steps fused, capturable Adam/AdamW (weight decay as wd / lr); on the CPU, where torch
    has that kernel too, it must make the updates the default optimisers make."""
    _, default = _bandit_updates(YOEOLearner.make_optimizers, 5)
    _, fused = _bandit_updates(lambda learner: learner.make_optimizers(capturable=True), 5)
    assert fused.optimizers["q"].defaults["fused"] and not default.optimizers["q"].defaults["fused"]
    for a, b in zip(fused.parameters(), default.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    torch.manual_seed(0)
    untrained = YOEOLearner(2, 1, YOEOConfig(n_step=1))
    assert any((a != b).any() for a, b in zip(default.parameters(), untrained.parameters())), "it trained"


def test_compile_losses_auto_compiles_on_cuda_and_for_long_cpu_runs_with_a_compiler(monkeypatch):
    """The default compiles the losses on CUDA, and on the CPU only where it pays (a stage of at least
    CPU_COMPILE_MIN_STEPS steps) and can work (a C++ compiler); an explicit bool wins."""
    import yoeo_policies.config as config_module

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    config = YOEOConfig()
    assert config.compile_losses == "auto"
    monkeypatch.setattr(config_module, "cxx_compiler_available", lambda: True)
    assert config.compiles_losses_on(cuda) and config.compiles_losses_on(cpu)  # 1M steps per stage
    config.value.steps = config.action_value.steps = CPU_COMPILE_MIN_STEPS - 1
    assert not config.compiles_losses_on(cpu) and config.compiles_losses_on(cuda)
    config.action_value.steps = CPU_COMPILE_MIN_STEPS
    assert config.compiles_losses_on(cpu) and not config.compiles_losses_on(torch.device("mps"))
    monkeypatch.setattr(config_module, "cxx_compiler_available", lambda: False)
    assert not config.compiles_losses_on(cpu) and config.compiles_losses_on(cuda)
    assert YOEOConfig(compile_losses=True).compiles_losses_on(cpu)
    assert not YOEOConfig.from_dict({"compile_losses": False}).compiles_losses_on(torch.device("cuda"))
    with pytest.raises(ValueError, match="compile_losses"):
        YOEOConfig(compile_losses="yes")  # type: ignore[arg-type]


def mixed_episodes(obs_dim: int = 3, act_dim: int = 2, seed: int = 0) -> EpisodeDataset:
    """Random episodes, terminal, truncated and unfinished, some shorter than n = 3."""
    rng = np.random.default_rng(seed)
    eps = []
    for i, length in enumerate([8, 2, 5, 1, 11, 4, 6]):
        term, trunc = np.zeros(length, bool), np.zeros(length, bool)
        term[-1], trunc[-1] = i % 3 == 0, i % 3 == 1
        eps.append(Episode(rng.standard_normal((length + 1, obs_dim)).astype(np.float32),
                           rng.uniform(-1, 1, (length, act_dim)).astype(np.float32), rng.standard_normal(length),
                           term, trunc))
    return EpisodeDataset(eps, dataset_id="mixed-episodes")


def stage2_learner(value_members: int, q_members: int) -> tuple[YOEOLearner, NStepSampler]:
    """A learner whose Y has had a few updates (so members and levels differ), on ``mixed_episodes``."""
    torch.manual_seed(0)
    config = small_config(n_step=3)
    config.value.ensemble_size, config.action_value.ensemble_size = value_members, q_members
    config.value.lr = 1e-2
    sampler = NStepSampler(mixed_episodes(), n=3, truncation="bootstrap")
    learner = YOEOLearner(3, 2, config)
    for _ in range(5):
        learner.value_step(sampler.sample(32, value_members))
    return learner, sampler


@pytest.mark.parametrize("value_members, q_members", [(2, 2), (5, 3)])
def test_the_stage2_value_level_table_gives_y_of_each_batch(value_members, q_members):
    learner, sampler = stage2_learner(value_members, q_members)
    assert ((sampler.discounts > 0) & ~sampler.next_action_valid).any()  # truncated ends bootstrap from s_T
    table = learner.stage2_value_levels(sampler, chunk_rows=7)  # chunks that split episodes
    assert table.shape == (q_members, sampler.num_states, 3)
    torch.testing.assert_close(learner.stage2_value_levels(sampler), table, rtol=1e-6, atol=1e-6)
    for seed in range(3):
        batch = sampler.sample(64, q_members, generator=torch.Generator().manual_seed(seed))
        got = lookup_value_levels(table, batch.indices)
        with torch.no_grad():
            at_next = learner._y_levels(batch.next_observations, learner.stage2_levels)
            at_start = learner._y_levels(batch.observations, learner.stage2_levels)
        torch.testing.assert_close(got[..., 0], at_next[..., 0], rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(got[..., 1:], at_start[..., 1:], rtol=1e-6, atol=1e-6)
    # the three levels differ, and so do the members, so that a swapped column or member would show
    assert (table[..., 1] - table[..., 2]).abs().min() > 1e-4
    assert (table[0] - table[1]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="chunk_rows"):
        learner.stage2_value_levels(sampler, chunk_rows=0)


@pytest.mark.parametrize("value_members, q_members", [(2, 2), (5, 3)])
def test_action_value_loss_from_the_table_equals_the_loss_that_runs_y(value_members, q_members):
    learner, sampler = stage2_learner(value_members, q_members)
    table = learner.stage2_value_levels(sampler)
    batch = sampler.sample(64, q_members, generator=torch.Generator().manual_seed(1))
    torch.manual_seed(5)
    loss, metrics = learner.action_value_loss(batch)
    torch.manual_seed(5)
    table_loss, table_metrics = learner.action_value_loss(batch, lookup_value_levels(table, batch.indices))
    torch.testing.assert_close(table_loss, loss, rtol=1e-6, atol=1e-6)
    assert table_metrics.keys() == metrics.keys() and {"q/policy_violation", "q/uniform_violation"} <= metrics.keys()
    for key in metrics:
        torch.testing.assert_close(table_metrics[key], metrics[key], rtol=1e-6, atol=1e-6, msg=key)


def _episode(length: int, terminal: bool, offset: float) -> Episode:
    obs = np.full((length + 1, 2), offset, np.float32)
    obs[:, 1] = np.arange(length + 1)
    ends = np.zeros(length, bool)
    ends[-1] = True
    return Episode(obs, np.zeros((length, 1), np.float32), np.ones(length, np.float32), ends & terminal,
                   ends & (not terminal))


def test_diagnostics_compare_with_monte_carlo_returns_that_no_truncation_cut():
    """gamma = 0.99: H = 459 steps, so of a 1000-step truncated episode the first 542 states count as uncut (at least
    459 rewards remain), every state of a terminal episode does; states are drawn from those when there are
    enough, and from all otherwise."""
    from yoeo_policies.diagnostics import diagnostic_rows, select_states, uncut_mc_returns

    truncated = np.array([True, True, True, False])
    assert uncut_mc_returns(truncated, np.array([459, 458, 1, 1]), 0.99).tolist() == [True, False, False, True]
    assert uncut_mc_returns(truncated, np.array([10**6, 10**6, 10**6, 1]), 1.0).tolist() == [False, False, False, True]

    data = EpisodeDataset([_episode(1000, terminal=False, offset=0.0), _episode(50, terminal=True, offset=1.0)],
                          dataset_id="truncated-and-terminal")
    sampler = NStepSampler(data, n=10, gamma=0.99)
    rows, summary = diagnostic_rows(sampler, 400, gamma=0.99, seed=0)
    timestep, episode = sampler.timestep.numpy()[rows], sampler.episode_index.numpy()[rows]
    assert rows.size == 400 and summary["cut_states_in_selection"] == 0.0
    assert timestep[episode == 0].max() <= 1000 - 459
    assert summary["uncut_states_in_dataset"] == pytest.approx((542 + 50) / 1050)
    everything, summary = diagnostic_rows(sampler, 1000, gamma=0.99, seed=0)
    assert everything.size == 1000 and summary["cut_states_in_selection"] > 0, "too few uncut states: all rows"
    assert select_states(10, 3, eligible=np.arange(10) < 5).max() < 5


def test_compiled_updates_of_many_learners_stay_under_dynamos_recompile_limit() -> None:
    """Each learner's compiled optimiser steps are three more compilations of ``Optimizer.step``: a process with
    ten learners (a suite) needs room for 30 of them, where dynamo's default limit is 8."""
    import torch._dynamo.config as dynamo_config

    # (config.patch, not pytest's monkeypatch: that restores a module attribute by deleting it, which hides
    # a torch config entry for the rest of the session)
    with dynamo_config.patch(recompile_limit=8):
        learners = [YOEOLearner(3, 2, YOEOConfig()) for _ in range(10)]
        for learner in learners:
            learner.make_optimizers()
            learner.compile_updates()  # recreates the three optimisers as compiled multi-tensor ones
        assert dynamo_config.recompile_limit > 3 * len(learners)
        plain = YOEOLearner(3, 2, YOEOConfig())
        before = dynamo_config.recompile_limit
        plain.make_optimizers()  # eager optimiser steps need no room
        assert dynamo_config.recompile_limit == before
    assert dynamo_config.recompile_limit >= 8
