"""YOEO's debugging feature: value estimates against Monte-Carlo returns on dataset states (paper, Sec. 4 / Fig. 1).

Because Y and Q estimate the *behaviour* policy's values, their predictions on dataset states can be checked
directly against the discounted Monte-Carlo returns observed in the data.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ._io import write_figure_png
from .nn import ActionValueEnsemble, QuantileValueEnsemble

#: Quantile levels used to estimate E[Y(s)] by the midpoint rule.
EXPECTATION_LEVELS = (np.arange(32, dtype=np.float32) + 0.5) / 32


@dataclass
class ValueAgreement:
    """How well an estimate tracks Monte-Carlo returns over a set of dataset states."""

    states: int
    correlation: float  # Pearson correlation between estimate and MC return
    bias: float  # mean(estimate - MC)
    rmse: float
    mc_mean: float
    estimate_mean: float

    @classmethod
    def of(cls, estimate: np.ndarray, mc: np.ndarray) -> "ValueAgreement":
        estimate, mc = np.asarray(estimate, np.float64), np.asarray(mc, np.float64)
        corr = float(np.corrcoef(estimate, mc)[0, 1]) if estimate.std() > 0 and mc.std() > 0 else float("nan")
        return cls(
            states=int(mc.size),
            correlation=corr,
            bias=float((estimate - mc).mean()),
            rmse=float(np.sqrt(((estimate - mc) ** 2).mean())),
            mc_mean=float(mc.mean()),
            estimate_mean=float(estimate.mean()),
        )

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


#: A Monte-Carlo return counts as uncut when the discount weight of what a truncation cut off is at most this.
MC_CUT_TOLERANCE = 0.01


def select_states(num_available: int, num_states: int, seed: int = 0,
                  eligible: np.ndarray | None = None) -> np.ndarray:
    """A fixed random subset of dataset rows for the diagnostics, drawn from the ``eligible`` rows (a boolean mask;
    default all) when there are at least ``num_states`` of them, else from all rows."""
    rng = np.random.default_rng(seed)
    pool = np.arange(num_available)
    if eligible is not None and int(eligible.sum()) >= min(num_states, num_available):
        pool = pool[eligible]
    if num_states >= pool.size:
        return pool
    return np.sort(rng.choice(pool, size=num_states, replace=False))


def uncut_mc_returns(truncated: np.ndarray, steps_to_end: np.ndarray, gamma: float,
                     tolerance: float = MC_CUT_TOLERANCE) -> np.ndarray:
    """Which states' Monte-Carlo returns are (nearly) the discounted return of the behaviour policy: their episode
    ended in a terminal, or at least ``H`` steps remain before its truncation, with ``gamma^H <= tolerance``. Near a
    timeout the observed return is cut short, while Y and Q estimate the return that goes on (every HalfCheetah
    episode is truncated at 1000 steps), so comparing them there measures the truncation, not the estimate."""
    horizon = math.inf if gamma >= 1.0 else math.ceil(math.log(tolerance) / math.log(gamma))
    return ~truncated | (steps_to_end >= horizon)


def diagnostic_rows(sampler: Any, num_states: int, gamma: float, seed: int = 0) -> tuple[np.ndarray, dict[str, Any]]:
    """The start states of an ``NStepSampler`` the diagnostics compare with Monte-Carlo returns, preferring those
    whose return is uncut (:func:`uncut_mc_returns`), and a summary of the choice for the report."""
    episode = sampler.episode_index.cpu().numpy()
    steps_to_end = np.bincount(episode)[episode] - sampler.timestep.cpu().numpy()
    uncut = uncut_mc_returns(sampler.mc_truncated.cpu().numpy(), steps_to_end, gamma)
    rows = select_states(sampler.num_states, num_states, seed=seed, eligible=uncut)
    return rows, {
        "uncut_rule": f"terminal episode, or at least H steps before a truncation with gamma^H <= {MC_CUT_TOLERANCE}",
        "uncut_states_in_dataset": float(uncut.mean()),
        "cut_states_in_selection": float((~uncut[rows]).mean()),
    }


@torch.no_grad()
def value_expectation(value: QuantileValueEnsemble, obs: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """``E[Y_e(s)]`` per member, ``(E, B)``, by averaging 32 evenly spaced quantiles."""
    levels = torch.as_tensor(EXPECTATION_LEVELS, device=obs.device)
    out = []
    for start in range(0, obs.shape[0], chunk):
        part = obs[start : start + chunk]
        batch = part.unsqueeze(0).expand(value.ensemble_size, -1, -1)
        taus = levels.expand(value.ensemble_size, part.shape[0], -1)
        out.append(value(batch, taus).mean(dim=-1))
    return torch.cat(out, dim=1)


@torch.no_grad()
def value_diagnostics(
    value: QuantileValueEnsemble, obs: torch.Tensor, mc_returns: np.ndarray
) -> dict[str, object]:
    """Stage-1 check: each member's E[Y(s)] and its median Y(s; 0.5) against MC returns."""
    expectation = value_expectation(value, obs).cpu().numpy()
    median = value.quantile(obs, 0.5).cpu().numpy()
    return {
        "ensemble_mean": ValueAgreement.of(expectation.mean(0), mc_returns).to_dict(),
        "members": [ValueAgreement.of(row, mc_returns).to_dict() for row in expectation],
        "median_members": [ValueAgreement.of(row, mc_returns).to_dict() for row in median],
    }


@torch.no_grad()
def action_value_diagnostics(
    q: ActionValueEnsemble,
    value: QuantileValueEnsemble,
    obs: torch.Tensor,
    actions: torch.Tensor,
    mc_returns: np.ndarray,
    uniform_samples: int = 100,
    seed: int = 0,
) -> tuple[dict[str, object], dict[str, np.ndarray]]:
    """Stage-2 check: min-ensemble Q on dataset (s, a) against MC, and Q at uniform actions against Y's bound.

    Returns the metrics and the arrays the plot needs.
    """
    q_data = q.min_members(obs, actions).cpu().numpy()
    generator = torch.Generator(device=obs.device).manual_seed(seed)
    probe = obs[: min(obs.shape[0], 512)]
    uniform = torch.rand(probe.shape[0], uniform_samples, actions.shape[-1], generator=generator, device=obs.device)
    uniform = uniform * 2 - 1
    q_uniform = q.min_members(probe.unsqueeze(1).expand(-1, uniform_samples, -1), uniform).cpu().numpy()
    upper = value.quantile(probe, 0.9)[: q.ensemble_size].min(dim=0).values.cpu().numpy()
    metrics = {
        "on_policy_min_q": ValueAgreement.of(q_data, mc_returns).to_dict(),
        "uniform_actions": {
            "states": int(probe.shape[0]),
            "samples_per_state": uniform_samples,
            "mean_q_minus_mc": float((q_uniform.mean(1) - mc_returns[: probe.shape[0]]).mean()),
            "fraction_above_y_0.9": float((q_uniform > upper[:, None]).mean()),
            "mean_best_uniform_q_minus_data_q": float((q_uniform.max(1) - q_data[: probe.shape[0]]).mean()),
        },
    }
    arrays = {"q_data": q_data, "q_uniform": q_uniform, "mc": mc_returns}
    return metrics, arrays


#: An action component at least this close to a bound of [-1, 1] counts as saturated (the actor's tanh output).
SATURATION_LEVEL = 0.99


@torch.no_grad()
def actor_diagnostics(actor: Callable[[torch.Tensor], torch.Tensor], q: ActionValueEnsemble, obs: torch.Tensor,
                      actions: torch.Tensor) -> dict[str, float]:
    """Stage-2 check of the actor on dataset states (actions normalised to [-1, 1]): how many of its action
    components sit at a bound (a tanh that saturated early passes almost no gradient back), the same for the data's
    actions, its mean distance to the data's action, and its min-ensemble Q against the data action's."""
    proposed = actor(obs)
    return {
        "states": int(obs.shape[0]),
        "saturated_fraction": float((proposed.abs() >= SATURATION_LEVEL).float().mean()),
        "data_saturated_fraction": float((actions.abs() >= SATURATION_LEVEL).float().mean()),
        "mean_abs_action_minus_data": float((proposed - actions).abs().mean()),
        "mean_min_q_actor_minus_data": float((q.min_members(obs, proposed) - q.min_members(obs, actions)).mean()),
    }


def plot_value_diagnostics(
    path: str | Path,
    mc_returns: np.ndarray,
    value_estimate: np.ndarray,
    q_data: np.ndarray | None = None,
    q_uniform: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """A PNG like the paper's Figure 1: estimates vs MC return, and Q at uniform actions for 4 states."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 1 + (q_data is not None) + (4 if q_uniform is not None else 0)
    fig, axes = plt.subplots(1, panels, figsize=(3.2 * panels, 3.2), squeeze=False)
    axes = axes[0]
    lo, hi = float(np.min(mc_returns)), float(np.max(mc_returns))
    axes[0].scatter(mc_returns, value_estimate, s=2, alpha=0.3, color="tab:green")
    axes[0].plot([lo, hi], [lo, hi], color="black", lw=1)
    axes[0].set(xlabel="Monte-Carlo return", ylabel="E[Y(s)]", title="stage 1: Y vs MC")
    index = 1
    if q_data is not None:
        axes[1].scatter(mc_returns, q_data, s=2, alpha=0.3, color="tab:blue")
        axes[1].plot([lo, hi], [lo, hi], color="black", lw=1)
        axes[1].set(xlabel="Monte-Carlo return", ylabel="min_e Q(s, a)", title="stage 2: Q on data vs MC")
        index = 2
    if q_uniform is not None:
        rows = np.linspace(0, q_uniform.shape[0] - 1, 4).astype(int)
        for ax, row in zip(axes[index:], rows):
            ax.hist(q_uniform[row], bins=20, color="tab:blue", alpha=0.7)
            ax.axvline(mc_returns[row], color="black", lw=1.5)
            ax.set(xlabel="Q(s, b), b ~ U", title=f"state {row}: MC={mc_returns[row]:.1f}")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return write_figure_png(fig, path)
