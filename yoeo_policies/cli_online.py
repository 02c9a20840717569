"""``yoeo online-train``: train the SAC behaviour policies of a locomotion task (resumable)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def _config(args: argparse.Namespace) -> Any:
    from .online import OnlineTrainConfig, SACConfig

    if args.resume:
        from .online.state_io import read_json
        from .online.trainer import CONFIG_FILE

        config = OnlineTrainConfig.from_dict(read_json(Path(args.out) / CONFIG_FILE, "run config")["config"])
    elif args.config:
        config = OnlineTrainConfig.from_dict(json.loads(Path(args.config).read_text()))
    else:
        config = OnlineTrainConfig(env_id=args.env)
    data = config.to_dict()
    data["env_id"] = args.env
    for key, value in _run_overrides(args).items():
        data[key] = value
    sac = dict(data["sac"])
    sac.update(_sac_overrides(args))
    data["sac"] = SACConfig.from_dict(sac).to_dict()
    return OnlineTrainConfig.from_dict(data)


def _run_overrides(args: argparse.Namespace) -> dict[str, Any]:
    given = {"num_envs": args.num_envs, "total_env_steps": args.steps, "seed": args.seed, "backend": args.backend,
             "snapshot_interval": args.snapshot_interval, "archive_envs": args.archive_envs,
             "medium_replay_size": args.medium_replay_size, "checkpoint_interval_s": args.checkpoint_interval}
    return {k: v for k, v in given.items() if v is not None}


def _sac_overrides(args: argparse.Namespace) -> dict[str, Any]:
    given = {"batch_size": args.batch_size, "updates_per_iteration": args.updates_per_iteration,
             "buffer_size": args.buffer_size, "learning_starts": args.learning_starts,
             "capture": None if args.capture is None else args.capture}
    return {k: v for k, v in given.items() if v is not None}


def cmd_online_train(args: argparse.Namespace) -> int:
    """Train (or resume) a SAC run, then print a JSON summary of the medium and expert choice."""
    from .online import RunStateError, train_online
    from .online.trainer import check_resume_overrides

    out = Path(args.out)
    try:
        if args.resume:
            check_resume_overrides(out, {"env_id": args.env, **_run_overrides(args), **_sac_overrides(args)})
        config = _config(args)
        result = train_online(config, out, device=args.device, resume=args.resume, time_limit=args.time_limit,
                              progress=not args.no_progress, finalize=not args.no_finalize)
    except (FileExistsError, RunStateError) as error:
        print(f"yoeo online-train: error: {error}", file=sys.stderr)
        return 2
    summary: dict[str, Any] = {"out": str(result.out_dir), "env_steps": result.env_steps,
                               "grad_steps": result.grad_steps, "stop_reason": result.stop_reason,
                               "timings": result.timings}
    if result.selection is not None:
        for role in ("medium", "expert"):
            chosen = result.selection[role]
            summary[role] = {"env_steps": chosen["env_steps"],
                             "return_mean": chosen["final_evaluation"]["return_mean"],
                             "return_std": chosen["final_evaluation"]["return_std"]}
        summary["behaviour_dir"] = str(result.behaviour_dir)
    if result.stop_reason == "time_limit":
        summary["resume"] = (f"yoeo online-train --env {config.env_id} --out {out} --resume "
                             f"[--steps N] [--time-limit S]")
    print(json.dumps(summary, indent=2))
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``online-train`` to the ``yoeo`` command line."""
    p = subparsers.add_parser(
        "online-train", help="train SAC online on many parallel worlds (the locomotion behaviour policies)",
        description="Train SAC on a vector env (MuJoCo Warp worlds on CUDA, Gymnasium MuJoCo on the CPU), "
                    "checkpointing as it goes; then evaluate the snapshots, choose medium and expert, and write "
                    "DIR/behaviour/ for dataset generation.")
    p.add_argument("--env", required=True, help="Gymnasium id (Hopper-v5, HalfCheetah-v5, Walker2d-v5, ...)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--num-envs", type=int, default=None, help="parallel worlds (default 1024)")
    p.add_argument("--steps", type=int, default=None,
                   help="total env steps over all worlds (default 20M); with --resume, a larger value extends "
                        "the run and one at or below the steps done only finalises it again")
    p.add_argument("--device", default="auto", help="torch device: auto (CUDA if available), cuda, cpu")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--backend", default=None, choices=["auto", "warp", "gymnasium"],
                   help="simulator (default auto: MuJoCo Warp on CUDA, Gymnasium MuJoCo C on the CPU)")
    p.add_argument("--seed", type=int, default=None, help="run seed (default 0)")
    p.add_argument("--time-limit", type=float, default=None,
                   help="stop collecting after this many seconds of this call (checkpoint, then finalise)")
    p.add_argument("--config", default=None, help="JSON file with a full OnlineTrainConfig")
    p.add_argument("--batch-size", type=int, default=None, help="SAC batch size (default 4096)")
    p.add_argument("--updates-per-iteration", type=int, default=None,
                   help="gradient steps per vector-env step (default 16)")
    p.add_argument("--buffer-size", type=int, default=None, help="replay capacity (default 2M)")
    p.add_argument("--learning-starts", type=int, default=None, help="random-action env steps first (default 25k)")
    p.add_argument("--capture", default=None, choices=["auto", "none"], help="CUDA-graph the SAC update on CUDA")
    p.add_argument("--snapshot-interval", type=int, default=None, help="env steps between snapshots (250k)")
    p.add_argument("--archive-envs", type=int, default=None, help="worlds archived for medium-replay (512)")
    p.add_argument("--medium-replay-size", type=int, default=None,
                   help="at most this many transitions exported for medium-replay (default 1M)")
    p.add_argument("--checkpoint-interval", type=float, default=None, help="seconds between checkpoints (120)")
    p.add_argument("--no-finalize", action="store_true", help="skip the snapshot evaluation and export")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_online_train)
