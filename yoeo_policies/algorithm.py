"""The YOEO update, read top to bottom like the paper's Algorithm 1.

Stage 1 trains ``Y_psi`` with n-step distributional TD (IQN quantile-Huber loss, EMA target). Stage 2 regresses
each ``Q_e`` onto ``R + gamma^n (1 - d) Y_e(s_{t+n}; 0.5)`` of its own fixed ``Y_e`` plus ``lambda R(s; theta)``
(Eq. 3), then the actor climbs ``min_e Q_e(s, pi(s))``. Actions live in the normalised box [-1, 1]^|A|.

Every step is a fixed sequence of tensor ops with no host synchronisation, so it can be captured in a CUDA graph.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Mapping
from typing import Any, Callable, NamedTuple

import torch
from torch import nn

from . import gemm_table
from .config import AUTOTUNE_INDUCTOR_OPTIONS, COMPILE_OPTIONS_SET_BY_AUTOTUNE, YOEOConfig, check_inductor_options
from .data.nstep import NStepBatch, NStepSampler
from .nn import (ActionValueEnsemble, DeterministicActor, QuantileValueEnsemble, kernels_and_biases,
                 set_weight_grad_splits)


def quantile_huber_loss(
    predictions: torch.Tensor, targets: torch.Tensor, taus: torch.Tensor, kappa: float
) -> torch.Tensor:
    """IQN loss per member: ``sum_i mean_j |tau_i - 1{delta_ij <= 0}| L_kappa(delta_ij) / kappa``, batch mean.

    Args:
        predictions: ``(E, B, N)`` quantiles at ``taus``.
        targets: ``(E, B, N')`` target samples (no gradient).
        taus: ``(E, B, N)``.
    Returns:
        ``(E,)`` loss of each member.
    """
    delta = targets.unsqueeze(2) - predictions.unsqueeze(3)  # (E, B, N, N')
    abs_delta = delta.abs()
    huber = torch.where(abs_delta <= kappa, 0.5 * delta.square(), kappa * (abs_delta - 0.5 * kappa))
    weight = (taus.unsqueeze(3) - (delta.detach() <= 0).to(delta.dtype)).abs()
    return (weight * huber / kappa).mean(dim=3).sum(dim=2).mean(dim=1)


def _ema_update(targets: list[torch.Tensor], sources: list[torch.Tensor], rate: float) -> None:
    """``target <- target + rate * (source - target)`` for every pair (the EMA target network update)."""
    torch._foreach_lerp_(targets, sources, rate)


def soft_upper_bound(bound: torch.Tensor, q_values: torch.Tensor, temperature: float) -> torch.Tensor:
    """Eq. 3's soft constraint ``T log[exp(Y/T) + sum_k exp(Q_k/T)]``; ``bound (E, B)``, ``q_values (E, B, K)``."""
    logits = torch.cat([bound.unsqueeze(-1), q_values], dim=-1) / temperature
    return temperature * torch.logsumexp(logits, dim=-1)


def lookup_value_levels(table: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """A batch's rows of a :meth:`YOEOLearner.stage2_value_levels` table in one gather.

    ``table (E, N, 3)``, ``indices (E, B)`` start states (``NStepBatch.indices``; member ``e`` reads its own
    table row ``e``) -> ``(E, B, 3)``.
    """
    return torch.gather(table, 1, indices.unsqueeze(-1).expand(-1, -1, table.shape[-1]))


def _compile_with_backward(fn: Callable[..., Any], options: dict[str, object]) -> Callable[..., Any]:
    """``torch.compile(fn)`` whose backward graph is compiled with its forward, in the calling thread.

    By default AOTAutograd compiles a backward lazily, during the first ``backward()``, which on CUDA runs in
    autograd's device thread; Inductor's choices handler (the gemm table's lookup) is per thread and would not
    apply there.
    """
    compiled = torch.compile(fn, dynamic=False, options=options)
    if not hasattr(torch._functorch.config, "force_non_lazy_backward_lowering"):  # older torch: lazy backward
        return compiled

    @functools.wraps(fn)
    def call(*args: Any, **kwargs: Any) -> Any:
        with torch._functorch.config.patch(force_non_lazy_backward_lowering=True):
            return compiled(*args, **kwargs)

    return call


_COMPILED_OPTIMIZER_STEPS = 0


def allow_compiled_optimizer_steps(count: int) -> None:
    """Raise dynamo's ``recompile_limit`` for ``count`` more compiled optimiser steps in this process.

    Every optimiser's compiled ``step`` is one more compilation of ``Optimizer.step``'s code, guarded on that
    optimiser object, and dynamo runs a code object eagerly once it has ``recompile_limit`` (8) of them: without
    this, the third learner of a process (a suite, a profile) stepped one of its optimisers eagerly, and its
    stage-2 step took 0.42 ms instead of 0.31 on an H100.
    """
    global _COMPILED_OPTIMIZER_STEPS
    _COMPILED_OPTIMIZER_STEPS += count
    config = torch._dynamo.config
    config.recompile_limit = max(config.recompile_limit, _COMPILED_OPTIMIZER_STEPS + 8)


class ActionSampleDraws(NamedTuple):
    """The random numbers behind one stage-2 step's regulariser actions (see
    :meth:`YOEOLearner.draw_action_samples`); a term that is off has ``None``."""

    noise: torch.Tensor | None  # (E, B, K, A) standard normal: the actor-proposed actions' noise before scaling
    uniform: torch.Tensor | None  # (E, B, K, A) uniform on [0, 1): the uniform actions before mapping to [-1, 1]


class YOEOLearner(nn.Module):
    """The networks, optimisers and the two update steps of YOEO."""

    def __init__(self, obs_dim: int, act_dim: int, config: YOEOConfig) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.config = obs_dim, act_dim, config
        vc, qc, ac = config.value, config.action_value, config.actor
        self.value = QuantileValueEnsemble(obs_dim, vc.ensemble_size, vc.hidden, vc.feature_dim, vc.num_cosines)
        self.value_target = copy.deepcopy(self.value).requires_grad_(False)
        self.q = ActionValueEnsemble(obs_dim, act_dim, qc.ensemble_size, qc.hidden)
        self.actor = DeterministicActor(obs_dim, act_dim, ac.hidden)
        set_weight_grad_splits(self, config.weight_grad_splits_on(None), config.weight_grad_split_max_fan_in)
        self._optimizers: dict[str, torch.optim.Optimizer] = {}
        self._optimizer_steps: dict[str, Callable[[], object]] = {}
        self._compiled_updates = False
        self._capturable = False
        self._ema = _ema_update
        self.gemm_table: str | None = None  # file name of the gemm table the compiled losses use (compile_losses)
        # Y levels of the stage-2 step (target median, tau_1, tau_2), kept on the module's device so that a
        # captured step makes no host-to-device copy.
        levels = torch.tensor([qc.target_quantile, qc.actor_quantile, qc.uniform_quantile])
        self.register_buffer("stage2_levels", levels, persistent=False)

    def compile_losses(self, autotune: str = "off", inductor_options: Mapping[str, object] | None = None) -> None:
        """Fuse the three loss computations (forward and backward) with ``torch.compile``.

        The losses and, through :meth:`compile_updates`, the optimiser steps and the EMA update are compiled;
        the step stays a fixed sequence of kernels, so it can still be captured in a CUDA graph. The steps draw
        their random numbers before the compiled losses (:meth:`draw_value_fractions`,
        :meth:`draw_action_samples`), from the generator they are given; a loss called without them draws with
        the eager generator (Inductor's ``fallback_random``), capture-safe and seeded like the eager step.
        ``autotune``:

        - ``"table"``: the matmul kernels recorded in the gemm table for this GPU's compute capability
          (:func:`yoeo_policies.gemm_table.find_table`), without benchmarking; matmuls it does not list, and devices
          without a table (the CPU), compile as with ``"off"``. :attr:`gemm_table` names the table used.
        - ``"gemm"``: Inductor benchmarks Triton matmul templates with fused epilogues against the BLAS kernels.
        - ``"full"``: ``"gemm"`` and every pointwise and reduction kernel tuned (``max_autotune``; much longer).
        - ``"off"``: none of these.

        ``inductor_options``: further Inductor config values for these compilations, by their dotted names
        (``{"triton.persistent_reductions": False}``), e.g. to profile how the small reductions are launched
        (training passes ``YOEOConfig.compile_inductor_options``). A name Inductor does not have, a value of
        another type, or a name that this method sets itself (:data:`COMPILE_OPTIONS_SET_BY_AUTOTUNE`) is
        refused before anything is compiled.
        """
        if autotune not in COMPILE_OPTIONS_SET_BY_AUTOTUNE:
            raise ValueError(f"autotune must be 'off', 'table', 'gemm' or 'full', got {autotune!r}")
        options: dict[str, object] = {"fallback_random": True}
        extra = check_inductor_options(inductor_options or {}, autotune)
        table_path = None
        if autotune == "table":
            table_path = gemm_table.table_for_compile(next(self.parameters()).device, autotune)
            if table_path is not None:
                options.update(gemm_table.table_compile_options(gemm_table.read_table(table_path)["entries"]))
        else:
            options.update(AUTOTUNE_INDUCTOR_OPTIONS[autotune])
        options.update(extra)
        self.gemm_table = None
        if table_path is not None:
            gemm_table.install_table_choices()
            self.gemm_table = table_path.name
        self._value_objective = _compile_with_backward(self._value_objective, options)  # type: ignore[method-assign]
        self.action_value_loss = _compile_with_backward(self.action_value_loss, options)  # type: ignore[method-assign]
        self.actor_loss = _compile_with_backward(self.actor_loss, options)  # type: ignore[method-assign]
        self.compile_updates()

    def compile_updates(self) -> None:
        """Compile the optimiser steps and the EMA update with ``torch.compile``.

        Inductor fuses each into a few Triton kernels over all parameters, where torch's fused multi-tensor
        Adam, in 65,536-element chunks, runs about 14 thread blocks for networks this size (46 us of a 486 us
        stage-1 step on an H100). The optimisers are recreated as multi-tensor (``foreach``) ones for that:
        call this before training or before restoring optimiser state.
        """
        self._compiled_updates = True
        self._ema = torch.compile(_ema_update, dynamic=False)
        if self._optimizers:
            self.make_optimizers(capturable=self._capturable)

    # ------------------------------------------------------------------ optimisers
    def make_optimizers(self, capturable: bool = False) -> None:
        """(Re)create the three optimisers on the module's current device, and set the layers' weight-gradient
        splits for that device (``YOEOConfig.weight_grad_splits_on``): call it before :meth:`compile_losses`."""
        vc, qc, ac = self.config.value, self.config.action_value, self.config.actor
        set_weight_grad_splits(self, self.config.weight_grad_splits_on(next(self.parameters()).device),
                               self.config.weight_grad_split_max_fan_in)
        self._capturable = capturable
        if self._compiled_updates:  # the multi-tensor step, which torch.compile fuses
            fused: dict[str, bool] = {"capturable": capturable, "foreach": True}
        else:
            fused = {"capturable": True, "fused": True} if capturable else {}
        self._optimizers["value"] = torch.optim.Adam(self.value.parameters(), lr=vc.lr, eps=vc.adam_eps, **fused)
        kernels, biases = kernels_and_biases(self.q)
        # TFA's decoupled decay is w <- w - wd * w per step; torch's AdamW applies lr * wd, hence wd / lr.
        self._optimizers["q"] = torch.optim.AdamW(
            [{"params": kernels, "weight_decay": qc.weight_decay / qc.lr}, {"params": biases, "weight_decay": 0.0}],
            lr=qc.lr,
            **fused,
        )
        self._optimizers["actor"] = torch.optim.Adam(self.actor.parameters(), lr=ac.lr, eps=ac.adam_eps, **fused)
        if self._compiled_updates:
            allow_compiled_optimizer_steps(len(self._optimizers))
        self._optimizer_steps = {
            name: torch.compile(optimizer.step) if self._compiled_updates else optimizer.step
            for name, optimizer in self._optimizers.items()
        }

    @property
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        if not self._optimizers:
            self.make_optimizers()
        return self._optimizers

    # ------------------------------------------------------------------ stage 1
    def draw_value_fractions(
        self, members: int, size: int, device: torch.device, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The quantile fractions of one stage-1 step: ``taus (E, B, N)`` for the predictions and ``next_taus (E, B,
        N')`` for the target, uniform on [0, 1) from ``generator`` (``None``: torch's default for the device)."""
        vc = self.config.value
        taus = torch.rand(members, size, vc.num_quantiles, device=device, generator=generator)
        next_taus = torch.rand(members, size, vc.num_target_quantiles, device=device, generator=generator)
        return taus, next_taus

    def value_loss(self, batch: NStepBatch, taus: torch.Tensor | None = None,
                   next_taus: torch.Tensor | None = None) -> torch.Tensor:
        """Per-member n-step distributional TD loss of ``Y_psi``; returns ``(E,)``.

        ``taus``, ``next_taus``: the step's quantile fractions (:meth:`draw_value_fractions`); drawn here from
        torch's default generator when ``None``.
        """
        vc = self.config.value
        members, size = batch.returns.shape
        if taus is None or next_taus is None:
            taus, next_taus = self.draw_value_fractions(members, size, batch.returns.device)
        predictions = self.value(batch.observations, taus)
        with torch.no_grad():
            next_quantiles = self.value_target(batch.next_observations, next_taus)
            targets = batch.returns.unsqueeze(-1) + batch.discounts.unsqueeze(-1) * next_quantiles
        return quantile_huber_loss(predictions, targets, taus, vc.huber_kappa)

    def _value_objective(self, batch: NStepBatch, taus: torch.Tensor,
                         next_taus: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The summed stage-1 loss to differentiate and the members' mean loss to log (one compiled region)."""
        losses = self.value_loss(batch, taus, next_taus)
        return losses.sum(), losses.detach().mean()

    def value_step(self, batch: NStepBatch, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """One stage-1 update of every Y member and its EMA target.

        The quantile fractions come from ``generator`` (``None``: torch's default generator), drawn outside the
        compiled loss, so that a run can draw from a generator of its own.
        """
        optimizer = self.optimizers["value"]
        members, size = batch.returns.shape
        taus, next_taus = self.draw_value_fractions(members, size, batch.returns.device, generator)
        total, mean_loss = self._value_objective(batch, taus, next_taus)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        self._optimizer_steps["value"]()
        with torch.no_grad():
            self._ema(list(self.value_target.parameters()), list(self.value.parameters()),
                      self.config.value.target_update_rate)
        return {"value/loss": mean_loss}

    # ------------------------------------------------------------------ stage 2
    def _y_levels(self, obs: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
        """``Y_e(s; tau)`` at fixed ``levels (L,)`` of the member paired with each ``Q_e``.

        ``obs (E_q, B, obs_dim)`` -> ``(E_q, B, L)``; with fewer Q than Y members the first ``E_q`` Y members serve.
        """
        members, size, _ = obs.shape
        value_members = self.value.ensemble_size
        if members < value_members:
            obs = torch.cat([obs, obs.new_zeros(value_members - members, size, obs.shape[-1])])
        taus = levels.expand(value_members, size, levels.shape[0])
        return self.value(obs, taus)[:members]

    @torch.no_grad()
    def stage2_value_levels(self, sampler: NStepSampler, chunk_rows: int = 8192) -> torch.Tensor:
        """The fixed Y levels of stage 2 for every start state of ``sampler``, to be gathered per batch.

        Returns ``(E_q, N, 3)`` on the sampler's device: ``[Y_e(s_{t+k}; 0.5), Y_e(s_t; tau_1), Y_e(s_t; tau_2)]``
        at the levels of :attr:`stage2_levels` for each Q member ``e`` (its paired Y member, as in the step) and
        start state. Y is evaluated once per distinct observation row (``sampler.observations``), ``chunk_rows``
        rows at a time, then indexed by ``sampler.next_index`` and ``sampler.state_index``. Valid while Y is left
        unchanged (stage 2); :func:`lookup_value_levels` gathers a batch's levels from it.
        """
        if chunk_rows < 1:
            raise ValueError(f"chunk_rows must be >= 1, got {chunk_rows}")
        observations = sampler.observations
        members, value_members = self.q.ensemble_size, self.value.ensemble_size
        levels = self.stage2_levels
        row_levels = observations.new_empty(members, observations.shape[0], levels.shape[0])
        for start in range(0, observations.shape[0], chunk_rows):
            rows = observations[start : start + chunk_rows]
            shared = rows.unsqueeze(0).expand(value_members, -1, -1)
            taus = levels.expand(value_members, rows.shape[0], levels.shape[0])
            row_levels[:, start : start + rows.shape[0]] = self.value(shared, taus)[:members]
        target, upper, lower = (row_levels[:, sampler.next_index, 0], row_levels[:, sampler.state_index, 1],
                                row_levels[:, sampler.state_index, 2])
        return torch.stack([target, upper, lower], dim=-1)

    def _regularizes(self) -> bool:
        qc = self.config.action_value
        return qc.regularizer_weight > 0 and (qc.use_actor_regularizer or qc.use_uniform_regularizer)

    def draw_action_samples(
        self, members: int, size: int, device: torch.device, generator: torch.Generator | None = None
    ) -> ActionSampleDraws:
        """The random numbers of one stage-2 step's regulariser actions, from ``generator`` (``None``: torch's
        default for the device): standard normal noise ``(E, B, K, A)`` for the actor-proposed actions and uniform
        ``[0, 1)`` draws ``(E, B, K, A)`` for the uniform ones, each ``None`` where its term is off."""
        qc = self.config.action_value
        shape = (members, size, qc.num_action_samples, self.act_dim)
        regularize = self._regularizes()
        noise = (torch.randn(shape, device=device, generator=generator)
                 if regularize and qc.use_actor_regularizer else None)
        uniform = (torch.rand(shape, device=device, generator=generator)
                   if regularize and qc.use_uniform_regularizer else None)
        return ActionSampleDraws(noise, uniform)

    def action_value_loss(
        self, batch: NStepBatch, value_levels: torch.Tensor | None = None,
        draws: ActionSampleDraws | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Eq. 2 with Eq. 3 for every ``Q_e`` on its own batch; returns the summed loss and metrics.

        ``value_levels (E, B, 3)``: the batch's Y levels (median at s_{t+n}, tau_1 and tau_2 at s_t), e.g.
        gathered from :meth:`stage2_value_levels` by :func:`lookup_value_levels`; when ``None`` they come from one
        pass of Y here. ``draws``: the regulariser actions' random numbers (:meth:`draw_action_samples`); drawn
        here from torch's default generator when ``None``. Q on data, actor-proposed and uniform actions comes from
        one pass of Q, to keep the step to few kernels.
        """
        qc = self.config.action_value
        obs, actions = batch.observations, batch.actions
        members, size, _ = obs.shape
        samples = qc.num_action_samples
        regularize = self._regularizes()
        if draws is None:
            draws = self.draw_action_samples(members, size, obs.device)
        with torch.no_grad():
            if value_levels is None:
                both = torch.cat([batch.next_observations, obs], dim=1)
                y = self._y_levels(both, self.stage2_levels)  # (E, 2B, 3)
                next_median, bound_hi, bound_lo = y[:, :size, 0], y[:, size:, 1], y[:, size:, 2]
            else:
                next_median, bound_hi, bound_lo = value_levels.unbind(-1)
            targets = batch.returns + batch.discounts * next_median
            groups = [actions.unsqueeze(2)]
            if regularize and qc.use_actor_regularizer:
                assert draws.noise is not None
                noise = (draws.noise * qc.actor_noise_std).clamp(-qc.actor_noise_clip, qc.actor_noise_clip)
                groups.append((self.actor(obs).unsqueeze(2) + noise).clamp(-1.0, 1.0))
            if regularize and qc.use_uniform_regularizer:
                assert draws.uniform is not None
                groups.append(draws.uniform * 2.0 - 1.0)
            all_actions = torch.cat(groups, dim=2)  # (E, B, 1 [+ K] [+ K], A)
        q_all = self.q(obs.unsqueeze(2).expand(-1, -1, all_actions.shape[2], -1), all_actions)
        q_data = q_all[:, :, 0]
        if qc.td_loss == "huber":
            td = nn.functional.huber_loss(q_data, targets, reduction="none", delta=1.0)
        else:
            td = 0.5 * (q_data - targets).square()
        loss = td.mean(dim=1)
        metrics = {"q/td_loss": td.mean().detach(), "q/data_q": q_data.mean().detach()}
        if regularize:
            regularizer = torch.zeros_like(loss)
            offset = 1
            terms = ((qc.use_actor_regularizer, bound_hi, "policy"), (qc.use_uniform_regularizer, bound_lo, "uniform"))
            for enabled, bound, name in terms:
                if not enabled:
                    continue
                q_samples = q_all[:, :, offset : offset + samples]
                offset += samples
                regularizer = regularizer + soft_upper_bound(bound, q_samples, qc.regularizer_temperature).mean(dim=1)
                metrics[f"q/{name}_q"] = q_samples.mean().detach()
                metrics[f"q/{name}_violation"] = (q_samples > bound.unsqueeze(-1)).float().mean()
            loss = loss + qc.regularizer_weight * regularizer
            metrics["q/regularizer"] = regularizer.mean().detach()
        metrics["q/loss"] = loss.mean().detach()
        return loss.sum(), metrics

    def actor_loss(self, obs: torch.Tensor) -> torch.Tensor:
        """``-E_s agg_e Q_e(s, pi(s))`` on ``obs (B, obs_dim)``."""
        q_values = self.q.all_members(obs, self.actor(obs))
        if self.config.actor.aggregation == "min":
            aggregated = q_values.min(dim=0).values
        else:
            aggregated = q_values.mean(dim=0)
        return -aggregated.mean()

    def action_value_step(
        self, batch: NStepBatch, value_levels: torch.Tensor | None = None, generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """Update theta with Eq. 2, then phi against the updated ``min_e Q_e`` on member 0's states.

        ``value_levels``: the batch's fixed Y levels, as in :meth:`action_value_loss` (``None``: computed here).
        The regulariser actions' random numbers come from ``generator`` (``None``: torch's default generator),
        drawn outside the compiled loss.
        """
        q_optimizer, actor_optimizer = self.optimizers["q"], self.optimizers["actor"]
        members, size, _ = batch.observations.shape
        draws = self.draw_action_samples(members, size, batch.observations.device, generator)
        loss, metrics = self.action_value_loss(batch, value_levels, draws)
        q_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self._optimizer_steps["q"]()

        actor_params = list(self.actor.parameters())
        actor_loss = self.actor_loss(batch.observations[0])
        actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward(inputs=actor_params)
        self._optimizer_steps["actor"]()
        metrics["actor/loss"] = actor_loss.detach()
        return metrics
