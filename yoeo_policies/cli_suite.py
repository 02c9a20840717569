"""``yoeo train-suite``: several training runs (datasets x algorithms x seeds) in one process."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from .suite import PLAN_FILE, SuitePlan, SuitePlanError, expand_runs, read_plan, recorded_plan, train_suite


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register ``train-suite``."""
    p = subparsers.add_parser(
        "train-suite", help="train several runs (datasets x algorithms x seeds) in one process, resumably",
        description="Advance several YOEO/BC runs in turns in one process (on CUDA each on its own stream, so "
                    "their small kernels overlap). Give a plan file, or --datasets with --algorithms and --seeds.")
    p.add_argument("plan", nargs="?", default=None,
                   help="suite plan JSON ({'runs': [{name, dataset, ...}]}); with --resume it may be left out to "
                        "continue the plan recorded in OUT/suite_plan.json")
    p.add_argument("--datasets", nargs="+", default=None, help="dataset specs, as for yoeo train --dataset")
    p.add_argument("--algorithms", nargs="+", default=["yoeo", "bc"], choices=["yoeo", "bc"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--value-steps", type=int, default=None, help="YOEO stage-1 steps (default: the paper's 1M)")
    p.add_argument("--q-steps", type=int, default=None, help="YOEO stage-2 steps (default: the paper's 1M)")
    p.add_argument("--bc-steps", type=int, default=None, help="BC steps (default 1M)")
    p.add_argument("--chunk-steps", type=int, default=None, help="steps per turn (default: the plan's, 200)")
    p.add_argument("--out", required=True, help="suite directory (one run directory per run inside)")
    p.add_argument("--device", default="auto")
    p.add_argument("--time-limit", type=float, default=None, help="stop after SECONDS, writing resume points")
    p.add_argument("--finish-by", type=float, default=None, metavar="SECONDS",
                   help="after SECONDS, runs in their last stage end it there and finish; the others stop "
                        "with resume points (keep --time-limit a margin above it for the diagnostics)")
    p.add_argument("--checkpoint-interval", type=float, default=120.0, help="seconds between resume points")
    p.add_argument("--resume", action="store_true", help="continue the runs' resume points")
    p.add_argument("--overwrite", action="store_true", help="start unfinished runs again")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_train_suite)


def build_plan(args: argparse.Namespace) -> SuitePlan:
    """The plan of the command line: the plan file, the cross product of ``--datasets``/``--algorithms``/
    ``--seeds``, or (``--resume`` with neither) the plan recorded in the suite directory; the ``--*-steps`` options
    override every run's steps."""
    if args.plan is not None and args.datasets is not None:
        raise SuitePlanError("give a plan file or --datasets, not both")
    if args.plan is not None:
        plan = read_plan(args.plan)
    elif args.datasets is not None:
        plan = SuitePlan(expand_runs(args.datasets, args.algorithms, args.seeds))
    elif args.resume:
        plan = recorded_plan(args.out)
    else:
        raise SuitePlanError("give a plan file or --datasets (or --resume alone, to continue the plan recorded in "
                             f"{Path(args.out) / PLAN_FILE})")
    for run in plan.runs:
        overrides: dict[str, Any] = run.config
        if run.algorithm == "yoeo":
            if args.value_steps is not None:
                overrides.setdefault("value", {})["steps"] = args.value_steps
            if args.q_steps is not None:
                overrides.setdefault("action_value", {})["steps"] = args.q_steps
        elif args.bc_steps is not None:
            overrides["steps"] = args.bc_steps
    if args.chunk_steps is not None:
        plan.chunk_steps = args.chunk_steps
    plan.validate()
    return plan


def cmd_train_suite(args: argparse.Namespace) -> int:
    from .cli import _load_dataset, dataset_spaces

    plan = build_plan(args)
    result = train_suite(
        plan, args.out, args.device, load_dataset=lambda spec: _load_dataset(spec, False),
        spaces_for=dataset_spaces, time_limit_s=args.time_limit, finish_by_s=args.finish_by, resume=args.resume,
        overwrite=args.overwrite, checkpoint_interval_s=args.checkpoint_interval, progress=not args.no_progress)
    print(f"{'run':<40} {'status':<11} steps")
    for run in result.runs:
        steps = ", ".join(f"{stage} {run.steps.get(stage, 0)}/{total}" + (
            f" ({run.wall_seconds[f'{stage}_seconds']:.1f} s)" if f"{stage}_seconds" in run.wall_seconds else "")
            for stage, total in run.totals.items())
        print(f"{run.name:<40} {run.status:<11} {steps}{' (ended early by --finish-by)' if run.ended_early else ''}")
    rate = result.steps_this_call / result.wall_seconds if result.wall_seconds > 0 else 0.0
    print(f"{result.steps_this_call} steps in {result.wall_seconds:.1f} s ({rate:.0f} steps/s over all runs) on "
          f"{result.device}; status in {Path(args.out) / 'suite.json'}")
    if not result.finished:
        again = " ".join(sys.argv[1:]) if sys.argv[1:2] == ["train-suite"] else f"train-suite ... --out {args.out}"
        if "--resume" not in again:
            again += " --resume"
        print(f"stopped ({result.stop_reason}); continue with: yoeo {again}")
    return 0
