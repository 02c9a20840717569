"""The YOEO training loop: stage 1 (Y), stage 2 (Q and actor), diagnostics and the checkpoint directory."""

from __future__ import annotations

import csv
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np
import torch
from tqdm.auto import tqdm

from . import diagnostics
from ._io import atomic_write_json
from .algorithm import YOEOLearner
from .capture import CapturedStep, should_capture
from .config import YOEOConfig
from .data.episodes import Episode, EpisodeDataset
from .data.nstep import NStepSampler


@dataclass
class TrainResult:
    """What :func:`train` produced."""

    learner: YOEOLearner
    out_dir: Path | None
    diagnostics: dict[str, Any]
    timings: dict[str, float]
    history: dict[str, list[dict[str, float]]] = field(default_factory=dict)


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``"auto"``/``None`` -> CUDA when available, else CPU."""
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (all devices) from one place."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def action_bounds(dataset: EpisodeDataset, action_space: Any | None) -> tuple[np.ndarray, np.ndarray]:
    """The Box the networks' [-1, 1] maps onto: the action space's, else [-1, 1] if the data fit in it."""
    if action_space is not None:
        low = np.asarray(action_space.low, dtype=np.float64)
        high = np.asarray(action_space.high, dtype=np.float64)
    else:
        low, high = -np.ones(dataset.act_dim), np.ones(dataset.act_dim)
    if low.shape != (dataset.act_dim,) or not np.all(np.isfinite(low)) or not np.all(np.isfinite(high)):
        raise ValueError(f"action space must be a finite Box of shape ({dataset.act_dim},), got low {low}")
    actions = np.concatenate([ep.actions for ep in dataset.episodes])
    tol = 1e-6 * np.maximum(1.0, high - low)
    if (actions < low - tol).any() or (actions > high + tol).any():
        raise ValueError(
            "dataset actions fall outside the action bounds "
            f"[{low.min():.3g}, {high.max():.3g}] (data range [{actions.min():.3g}, {actions.max():.3g}]); "
            "pass the environment's action_space"
        )
    return low, high


def normalise_actions(dataset: EpisodeDataset, low: np.ndarray, high: np.ndarray) -> EpisodeDataset:
    """A copy of the dataset with actions mapped affinely from [low, high] to [-1, 1]."""
    if np.allclose(low, -1.0) and np.allclose(high, 1.0):
        return dataset
    mid, half = (high + low) / 2, (high - low) / 2
    episodes = [
        Episode(ep.observations, np.clip((ep.actions - mid) / half, -1, 1), ep.rewards, ep.terminations, ep.truncations)
        for ep in dataset.episodes
    ]
    return EpisodeDataset(episodes, dataset.env_id, dataset.dataset_id, dataset.adapter,
                          dataset.ref_min_score, dataset.ref_max_score, dataset.metadata)


class MetricsLog:
    """Metrics every ``log_interval`` steps, kept in memory and appended to a CSV per stage."""

    def __init__(self, out_dir: Path | None) -> None:
        self.out_dir = out_dir
        self.history: dict[str, list[dict[str, float]]] = {}

    def record(self, stage: str, step: int, metrics: dict[str, torch.Tensor], rate: float) -> dict[str, float]:
        row = {"step": float(step), "steps_per_second": rate}
        row.update({key: float(value) for key, value in metrics.items()})
        rows = self.history.setdefault(stage, [])
        rows.append(row)
        if self.out_dir is not None:
            path = self.out_dir / f"{stage}_metrics.csv"
            new = not path.exists() or len(rows) == 1
            with open(path, "w" if new else "a", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=list(row))
                if new:
                    writer.writeheader()
                writer.writerow(row)
        return row


class LoopSettings(Protocol):
    """The fields of a configuration that :func:`run_steps` reads (``YOEOConfig`` and ``BCConfig`` have them)."""

    capture: str  # "auto", "cuda-graph" or "none"
    log_interval: int  # steps between logged metrics


def run_steps(
    name: str,
    step_fn: Callable[[], dict[str, torch.Tensor]],
    steps: int,
    config: LoopSettings,
    device: torch.device,
    log: MetricsLog,
    progress: bool,
) -> float:
    """Run ``steps`` updates of ``step_fn`` (CUDA-graph captured where ``config.capture`` says), logging its metrics
    as stage ``name`` every ``config.log_interval`` steps and at the end; returns wall seconds.

    The metrics are read back to the host only when they are logged.
    """
    if steps == 0:
        return 0.0
    capture = should_capture(config.capture, device) and steps > 8
    start = time.perf_counter()
    runner = CapturedStep(step_fn, capture=capture)
    done = runner.steps_done
    bar = tqdm(total=steps, desc=name, unit="step", disable=not progress, dynamic_ncols=True, mininterval=1.0)
    bar.update(done)
    last_time, last_step = time.perf_counter(), done
    metrics: dict[str, torch.Tensor] = {}
    while done < steps:
        metrics = runner()
        done += 1
        if done % config.log_interval == 0 or done == steps:
            now = time.perf_counter()
            rate = (done - last_step) / max(now - last_time, 1e-9)
            row = log.record(name, done, metrics, rate)
            last_time, last_step = now, done
            bar.set_postfix({k.split("/")[-1]: f"{v:.3g}" for k, v in row.items() if k.endswith("loss")})
            bar.update(done - bar.n)
    bar.update(steps - bar.n)
    bar.close()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start


def train(
    dataset: EpisodeDataset,
    config: YOEOConfig | None = None,
    out_dir: str | Path | None = None,
    device: str | torch.device | None = "auto",
    observation_space: Any | None = None,
    action_space: Any | None = None,
    progress: bool = True,
    env_id: str | None = None,
) -> TrainResult:
    """Train YOEO on an offline dataset.

    Args:
        dataset: the episodes (see :mod:`yoeo_policies.data`).
        config: hyperparameters; the paper's defaults when ``None``.
        out_dir: where to write ``config.json``, the checkpoint, metric CSVs and the diagnostics; nothing is
            written when ``None``.
        device: ``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"``, ...
        observation_space / action_space: the environment's spaces (recorded in the checkpoint; the action
            space's bounds define the normalised action box).
        progress: show progress bars.
        env_id: the Gymnasium env id the policies are for (default: the dataset's).
    """
    config = config or YOEOConfig()
    config.validate()
    env_id = env_id or dataset.env_id
    device = resolve_device(device)
    out_path = Path(out_dir) if out_dir is not None else None
    if out_path is not None:
        out_path.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out_path / "train_config.json", {
            "yoeo": config.to_dict(), "dataset_id": dataset.dataset_id, "env_id": env_id,
            "device": str(device), "dataset_sha256": dataset.sha256(),
        })
    seed_everything(config.seed)
    low, high = action_bounds(dataset, action_space)
    sampler = NStepSampler(normalise_actions(dataset, low, high), n=config.n_step, gamma=config.gamma,
                           truncation=config.truncation, device=device)
    learner = YOEOLearner(dataset.obs_dim, dataset.act_dim, config).to(device)
    learner.make_optimizers(capturable=should_capture(config.capture, device))
    if config.compiles_losses_on(device):
        learner.compile_losses()
    log = MetricsLog(out_path)
    timings: dict[str, float] = {}
    report: dict[str, Any] = {}

    rows = diagnostics.select_states(sampler.num_states, config.diagnostics_states, seed=config.seed)
    rows_t = torch.as_tensor(rows, device=device)
    diag_obs, diag_actions = sampler.states[rows_t], sampler.actions[rows_t]
    diag_mc = sampler.mc_returns[rows_t].cpu().numpy()

    value_members, q_members, batch = config.value.ensemble_size, config.action_value.ensemble_size, config.batch_size
    timings["stage1_seconds"] = run_steps(
        "stage1", lambda: learner.value_step(sampler.sample(batch, value_members)),
        config.value.steps, config, device, log, progress)
    report["stage1"] = diagnostics.value_diagnostics(learner.value, diag_obs, diag_mc)

    timings["stage2_seconds"] = run_steps(
        "stage2", lambda: learner.action_value_step(sampler.sample(batch, q_members)),
        config.action_value.steps, config, device, log, progress)
    stage2, arrays = diagnostics.action_value_diagnostics(learner.q, learner.value, diag_obs, diag_actions, diag_mc)
    report["stage2"] = stage2

    if out_path is not None:
        expectation = diagnostics.value_expectation(learner.value, diag_obs).mean(0).cpu().numpy()
        diagnostics.plot_value_diagnostics(
            out_path / "diagnostics.png", diag_mc, expectation, arrays["q_data"], arrays["q_uniform"],
            title=f"YOEO diagnostics: {dataset.dataset_id}")
        atomic_write_json(out_path / "diagnostics.json", _finite(report))
        _save(out_path, learner, dataset, config, observation_space, action_space, timings, env_id)
    return TrainResult(learner, out_path, report, timings, log.history)


def _finite(obj: Any) -> Any:
    """Replace NaN/inf by None so that the report is strict JSON."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


def _save(out_path: Path, learner: YOEOLearner, dataset: EpisodeDataset, config: YOEOConfig,
          observation_space: Any, action_space: Any, timings: dict[str, float], env_id: str | None) -> None:
    from .checkpoint import CheckpointMetadata, DatasetRecord, save_checkpoint

    save_checkpoint(out_path / "checkpoint", learner, CheckpointMetadata(
        env_id=env_id,
        observation_space=observation_space,
        action_space=action_space,
        adapter=dict(dataset.adapter),
        dataset=DatasetRecord.from_dataset(dataset),
        training={"stage1_steps": config.value.steps, "stage2_steps": config.action_value.steps, **timings},
    ))
