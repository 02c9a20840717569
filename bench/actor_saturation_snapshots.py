"""How saturated a trained run's actor is at each of its snapshots and at its end.

    python bench/actor_saturation_snapshots.py runs/suite/halfcheetah-medium-yoeo-s0 \
        --dataset pack:runs/packs/halfcheetah-medium

For every policy snapshot of the run (``snapshot_interval``, ``OUT/snapshots/``) and its final checkpoint, on the
first ``--states`` states of the dataset's first ``--episodes`` episodes: the fraction of the actor's action
components at a bound (|a| >= 0.99 in the normalised action space), the data's, the mean distance to the data's
actions and the actor's min-ensemble Q minus the data action's (``diagnostics.actor_diagnostics``, the measures
of the run's own ``diagnostics.json``). The final checkpoint is the float16 copy (``checkpoint-float16``, what
snapshots and shipped revisions hold) where the run has one, else ``checkpoint``. A CPU diagnostic, not a timing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from yoeo_policies.checkpoint import load_checkpoint  # noqa: E402
from yoeo_policies.cli import _load_dataset, dataset_spaces  # noqa: E402
from yoeo_policies.config import YOEOConfig  # noqa: E402
from yoeo_policies.data.nstep import NStepSampler  # noqa: E402
from yoeo_policies.diagnostics import actor_diagnostics  # noqa: E402
from yoeo_policies.text_table import text_table  # noqa: E402
from yoeo_policies.trainer import SNAPSHOT_DIR, normalise_actions  # noqa: E402

FLOAT16_COPY = "checkpoint-float16"


def checkpoints_of(run_dir: Path) -> list[Path]:
    """The run's snapshots in step order, then its final checkpoint."""
    root = run_dir / SNAPSHOT_DIR
    snapshots = sorted(p for p in root.iterdir() if (p / "config.json").is_file()) if root.is_dir() else []
    final = run_dir / FLOAT16_COPY if (run_dir / FLOAT16_COPY / "config.json").is_file() else run_dir / "checkpoint"
    if not (final / "config.json").is_file():
        raise SystemExit(f"{run_dir} has no final checkpoint ({FLOAT16_COPY}/ or checkpoint/): is it a finished run?")
    return snapshots + [final]


def saturation_rows(run_dir: Path, obs: torch.Tensor, actions: torch.Tensor) -> list[dict]:
    """One row per checkpoint of :func:`checkpoints_of` (``actions`` normalised to [-1, 1])."""
    rows = []
    for directory in checkpoints_of(run_dir):
        learner, metadata = load_checkpoint(directory)
        learner = learner.float()
        with torch.no_grad():
            measures = actor_diagnostics(learner.actor, learner.q, obs, actions)
        rows.append({"checkpoint": directory.name, "stage2_step": metadata.training.get("stage2_steps"), **measures})
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a training run's output directory (yoeo train --out, or a suite's run)")
    parser.add_argument("--dataset", required=True, help="the run's dataset, as for yoeo train: a pack, an HDF5 file, "
                                                         "a Minari id")
    parser.add_argument("--episodes", type=int, default=50, help="the first N episodes of the dataset")
    parser.add_argument("--states", type=int, default=5000, help="the first N states of those episodes")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.states < 1:
        raise SystemExit("--episodes and --states must be >= 1")
    dataset = _load_dataset(args.dataset, download=False)
    _, action_space = dataset_spaces(dataset)
    dataset = normalise_actions(dataclasses.replace(dataset, episodes=dataset.episodes[:args.episodes]),
                                np.asarray(action_space.low, np.float64), np.asarray(action_space.high, np.float64))
    defaults = YOEOConfig()
    sampler = NStepSampler(dataset, n=defaults.n_step, gamma=defaults.gamma)
    rows = saturation_rows(args.run, sampler.states[:args.states], sampler.actions[:args.states])
    header = ["checkpoint", "stage-2 step", "actor saturated", "data saturated", "mean |a - data|",
              "min-Q actor - data"]
    body = [[r["checkpoint"], str(r["stage2_step"]), f"{r['saturated_fraction']:.3f}",
             f"{r['data_saturated_fraction']:.3f}", f"{r['mean_abs_action_minus_data']:.3f}",
             f"{r['mean_min_q_actor_minus_data']:.2f}"] for r in rows]
    print("\n".join(text_table(header, body)))
    print(f"on the first {rows[0]['states']} states of the first {args.episodes} episodes of {args.dataset}")
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows, "args": {k: str(v) for k, v in vars(args).items()}},
                                        indent=2) + "\n")


if __name__ == "__main__":
    main()
