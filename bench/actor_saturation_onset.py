"""How fast YOEO's actor saturates at the start of stage 2, and whether the regulariser acts by then.

    python bench/actor_saturation_onset.py --dataset pack:runs/packs/halfcheetah-medium --episodes 100

Trains ``Y`` for ``--value-steps`` steps on the first ``--episodes`` episodes of the dataset, then runs stage-2 steps
(the paper's configuration otherwise) and prints, at the steps of ``--at``, on the first ``--states`` dataset
states: the fraction of the actor's action components at a bound (|a| >= 0.99), the data's, the fraction of the
regulariser's actor-proposed samples whose Q exceeds ``Y(s; tau_1)`` (where the regulariser acts), the actor's mean
absolute pre-tanh output, the actor's min-ensemble Q minus the data action's, and Q at the data actions.
``--standardise on`` runs the same on observations standardised by the episodes' mean and std (a diagnostic: neither
the paper nor the authors standardise). ``--compile-losses on`` steps with the compiled losses
(``YOEOLearner.compile_losses``, what training uses on CUDA) instead of the eager ones. A CPU diagnostic, not a timing:
it runs on 2 cores in a few minutes.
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

from yoeo_policies.algorithm import YOEOLearner  # noqa: E402
from yoeo_policies.cli import _load_dataset, dataset_spaces  # noqa: E402
from yoeo_policies.config import YOEOConfig  # noqa: E402
from yoeo_policies.data.nstep import NStepSampler  # noqa: E402
from yoeo_policies.diagnostics import actor_diagnostics  # noqa: E402
from yoeo_policies.text_table import text_table  # noqa: E402
from yoeo_policies.trainer import normalise_actions  # noqa: E402


def pre_tanh(learner: YOEOLearner, obs: torch.Tensor) -> torch.Tensor:
    """The actor's outputs before its tanh."""
    return learner.actor.net(obs.unsqueeze(0)).squeeze(0)


def onset(dataset, standardise: bool, value_steps: int, at: list[int], states: int, seed: int,
          compile_losses: bool = False) -> list[dict]:
    """The rows of one variant (see the module docstring)."""
    if standardise:
        stacked = np.concatenate([e.observations for e in dataset.episodes])
        mean, std = stacked.mean(axis=0), stacked.std(axis=0) + 1e-3
        dataset = dataclasses.replace(dataset, episodes=[
            dataclasses.replace(e, observations=((e.observations - mean) / std).astype(np.float32))
            for e in dataset.episodes])
    torch.manual_seed(seed)
    config = YOEOConfig(seed=seed)
    sampler = NStepSampler(dataset, n=config.n_step, gamma=config.gamma)
    learner = YOEOLearner(dataset.obs_dim, dataset.act_dim, config)
    learner.make_optimizers()
    if compile_losses:
        learner.compile_losses()
    obs, actions = sampler.states[:states], sampler.actions[:states]
    for _ in range(value_steps):
        learner.value_step(sampler.sample(config.batch_size, config.value.ensemble_size))
    with torch.no_grad():
        members = learner.q.ensemble_size
        levels = learner._y_levels(obs.unsqueeze(0).expand(members, -1, -1), learner.stage2_levels).mean(dim=(0, 1))
    rows = []
    for step in range(1, max(at) + 1):
        metrics = learner.action_value_step(sampler.sample(config.batch_size, config.action_value.ensemble_size))
        if step in at:
            with torch.no_grad():
                diag = actor_diagnostics(learner.actor, learner.q, obs, actions)
                rows.append({"observations": "standardised" if standardise else "raw", "step": step,
                             "saturated": diag["saturated_fraction"], "data_saturated": diag["data_saturated_fraction"],
                             "violation_tau1": float(metrics["q/policy_violation"]),
                             "mean_abs_pre_tanh": float(pre_tanh(learner, obs).abs().mean()),
                             "min_q_actor_minus_data": diag["mean_min_q_actor_minus_data"],
                             "data_q": float(metrics["q/data_q"]),
                             "y_levels": [float(v) for v in levels]})
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True, help="as for yoeo train: a pack, an HDF5 file or a Minari id")
    parser.add_argument("--episodes", type=int, default=100, help="the first N episodes of the dataset")
    parser.add_argument("--value-steps", type=int, default=500, help="stage-1 steps before stage 2")
    parser.add_argument("--at", type=int, nargs="+", default=[5, 10, 25, 50, 100, 200, 400],
                        help="stage-2 steps at which to measure")
    parser.add_argument("--states", type=int, default=5000, help="dataset states the measures use")
    parser.add_argument("--standardise", nargs="+", default=["off", "on"], choices=["off", "on"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--compile-losses", choices=["off", "on"], default="off",
                        help="step with the compiled losses (as training on CUDA does) instead of the eager ones")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.value_steps < 0 or args.states < 1 or min(args.at) < 1:
        raise SystemExit("--episodes, --states and --at must be >= 1 and --value-steps >= 0")
    dataset = _load_dataset(args.dataset, download=False)
    _, action_space = dataset_spaces(dataset)
    dataset = normalise_actions(dataclasses.replace(dataset, episodes=dataset.episodes[:args.episodes]),
                                np.asarray(action_space.low, np.float64), np.asarray(action_space.high, np.float64))
    rows = [row for choice in args.standardise
            for row in onset(dataset, choice == "on", args.value_steps, sorted(set(args.at)), args.states, args.seed,
                            args.compile_losses == "on")]
    header = ["observations", "stage-2 step", "actor saturated", "data saturated", "Q > Y(tau_1) at actor samples",
              "mean |pre-tanh|", "min-Q actor - data", "Q at data"]
    body = [[r["observations"], str(r["step"]), f"{r['saturated']:.3f}", f"{r['data_saturated']:.3f}",
             f"{r['violation_tau1']:.3f}", f"{r['mean_abs_pre_tanh']:.2f}", f"{r['min_q_actor_minus_data']:.1f}",
             f"{r['data_q']:.1f}"] for r in rows]
    print("\n".join(text_table(header, body)))
    for choice in args.standardise:
        levels = next(r["y_levels"] for r in rows if r["observations"] == ("standardised" if choice == "on" else "raw"))
        print(f"{'standardised' if choice == 'on' else 'raw'}: mean Y(s; 0.5 / tau_1 / tau_2) over the states after "
              f"{args.value_steps} stage-1 steps: " + " / ".join(f"{v:.1f}" for v in levels))
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows, "args": {k: str(v) for k, v in vars(args).items()}},
                                        indent=2) + "\n")


if __name__ == "__main__":
    main()
