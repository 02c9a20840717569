"""Recording the gemm table of the YOEO training step on this GPU (see :mod:`yoeo_policies.gemm_table`).

Both stages' losses are compiled with Inductor's matmul autotuning at the paper's network sizes on a random dataset
of the given observation and action sizes (only the shapes matter), one captured step each, and the winning kernel of
every matmul is written to the table, which is saved after every matmul and continued where a recording was cut short.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import gemm_table
from .algorithm import YOEOLearner
from .capture import CapturedStep
from .config import YOEOConfig
from .data.episodes import Episode, EpisodeDataset
from .data.nstep import NStepSampler
from .steps import training_step
from .trainer import cuda_matmul_tf32


def shape_dataset(obs_dim: int, act_dim: int, transitions: int = 20_000, seed: int = 0) -> EpisodeDataset:
    """A random dataset with the given sizes (random-walk observations, uniform actions, mixed episode ends)."""
    if obs_dim < 1 or act_dim < 1 or transitions < 1:
        raise ValueError(f"obs_dim, act_dim and transitions must be >= 1, got {obs_dim}, {act_dim}, {transitions}")
    rng = np.random.default_rng(seed)
    episodes, left = [], transitions
    while left > 0:
        length = min(left, int(rng.integers(50, 1000)))
        last = np.zeros(length, dtype=bool)
        last[-1] = True
        terminal = bool(rng.random() < 0.5)
        episodes.append(Episode(rng.standard_normal((length + 1, obs_dim)).cumsum(0) * 0.05,
                                rng.uniform(-1, 1, (length, act_dim)), rng.standard_normal(length),
                                last & terminal, last & (not terminal)))
        left -= length
    return EpisodeDataset(episodes, dataset_id="gemm-table-shapes")


def record_training_step_table(
    out: str | Path | None = None,
    obs_dim: int = 11,
    act_dim: int = 3,
    device: str | torch.device = "cuda",
    config: YOEOConfig | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Record (or continue) the gemm table of ``device`` for a training step of ``config`` (default: the paper's).

    ``out``: the table file (default: ``sm<capability>.json`` in the first :func:`~gemm_table.table_dirs` entry,
    i.e. ``$YOEO_GEMM_TABLE_DIR`` where set, else the package's table directory). An existing valid table there is
    continued: its matmuls are not autotuned again. Returns the complete document, also written to ``out``.
    Takes minutes: from an empty table on an H200, a recording stopped at 420 s had not finished stage 2.
    """
    device = torch.device(device)
    if device.type != "cuda":
        raise ValueError(f"gemm tables are recorded on a CUDA device, got {device}")
    config = config or YOEOConfig()
    path = Path(out) if out is not None else gemm_table.table_dirs()[0] / f"{gemm_table.capability_name(device)}.json"
    entries = gemm_table.read_table(path)["entries"] if path.is_file() else {}
    log(f"continuing {path}: {len(entries)} matmuls recorded before" if entries else f"recording {path}")
    recorded_for = {"obs_dim": obs_dim, "act_dim": act_dim, "batch_size": config.batch_size, "tf32": config.tf32,
                    "config": config.to_dict()}
    sampler = NStepSampler(shape_dataset(obs_dim, act_dim), n=config.n_step, gamma=config.gamma, device=device)
    seconds: dict[str, float] = {}

    def compile_and_run() -> None:
        torch.manual_seed(config.seed)
        with cuda_matmul_tf32(config.tf32):
            learner = YOEOLearner(obs_dim, act_dim, config).to(device)
            learner.make_optimizers(capturable=True)
            learner.compile_losses(autotune="gemm")
            for stage in ("stage1", "stage2"):
                began = time.perf_counter()
                CapturedStep(training_step(learner, sampler, config.batch_size, stage), capture=True)()
                torch.cuda.synchronize(device)
                seconds[stage] = round(time.perf_counter() - began, 1)
                log(f"{stage}: compiled, autotuned and captured in {seconds[stage]:.0f} s")

    def save_partial(partial: dict[str, list[dict[str, Any]]]) -> None:
        gemm_table.write_table(gemm_table.make_table_document(
            dict(sorted(partial.items())), device, recorded_for=recorded_for, complete=False), path)

    document = gemm_table.record_table(compile_and_run, device, entries, save_partial,
                                       recorded_for=recorded_for, complete=True)
    document["recording_s"] = seconds
    gemm_table.write_table(document, path)
    return document


def table_summary(document: dict[str, Any]) -> str:
    """A few lines describing a table document: where it was recorded and which kernels it holds."""
    kinds = Counter(configs[0]["template_id"] for configs in document["entries"].values())
    lines = [f"{document.get('capability')} table from {document.get('device_name')}, torch {document.get('torch')}, "
             f"triton {document.get('triton')}; {len(document['entries'])} matmuls"
             + ("" if document.get("complete", True) else " (incomplete: a recording cut short)"),
             "| kernel | matmuls |", "|---|---|"]
    lines += [f"| {kind} | {count} |" for kind, count in kinds.most_common()]
    return "\n".join(lines)
