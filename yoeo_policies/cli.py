"""The ``yoeo`` command line: ``train`` (YOEO, or ``--algorithm bc``), ``evaluate`` and ``quickstart`` (the README's
main job)."""

from __future__ import annotations

import argparse
import importlib
import json
import shlex
import sys
from pathlib import Path
from typing import Any, Sequence

from .bc import BCConfig
from .checkpoint import CheckpointError
from .config import CAPTURE_MODES, YOEOConfig

#: Modules that contribute sub-commands; each defines ``add_commands(subparsers) -> None``.
_COMMAND_MODULES: tuple[str, ...] = ("yoeo_policies.cli_registry", "yoeo_policies.cli_service",
                                      "yoeo_policies.cli_datasets", "yoeo_policies.cli_online",
                                      "yoeo_policies.cli_suite", "yoeo_policies.cli_suite_eval",
                                      "yoeo_policies.cli_gemm")


def _load_dataset(spec: str, download: bool):
    """Resolve ``--dataset``: an HDF5 path (``*.hdf5``/``*.h5``), ``synthetic:hopper[:STEPS]``, a dataset pack
    (``pack:DIR``, or a directory holding ``pack.json``; see ``data.pack``, checksums verified), or a Minari id."""
    path = Path(spec)
    if spec.startswith("pack:") or (path.is_dir() and (path / "pack.json").is_file()):
        from .data.pack import read_pack

        return read_pack(spec[len("pack:"):] if spec.startswith("pack:") else path)
    from .data import sources

    if path.suffix in (".hdf5", ".h5"):
        return sources.load_d4rl_hdf5(path)
    if spec.startswith("synthetic:"):
        from .data.synthetic import collect_hopper_dataset

        parts = spec.split(":")
        if parts[1] != "hopper":
            raise ValueError(f"unknown synthetic dataset {spec!r}; known: synthetic:hopper[:STEPS]")
        steps = int(parts[2]) if len(parts) > 2 else 5000
        return collect_hopper_dataset(num_steps=steps, seed=0)
    return sources.load_minari(spec, download=download)


def dataset_spaces(dataset, env_id: str | None = None):
    """The spaces a policy trained on ``dataset`` is for: ``env_id`` (default the dataset's) made with the
    ``env_kwargs`` the dataset records (e.g. FrankaKitchen-v1's four D4RL tasks, whose Dict observation differs
    from the bare env's)."""
    env_id = env_id or dataset.env_id
    kwargs = dataset.metadata.get("env_kwargs") if isinstance(dataset.metadata, dict) else None
    if not isinstance(kwargs, dict):
        kwargs = _layout_env_kwargs(dataset, env_id)
    return _env_spaces(env_id, kwargs)


def _layout_env_kwargs(dataset, env_id: str | None) -> dict | None:
    """The env kwargs under which the env's Dict observation has the layout of the dataset's ``dict_flatten``
    adapter (FrankaKitchen-v1: the tasks under ``achieved_goal``), for datasets that record no ``env_kwargs``;
    ``None`` for flat datasets and envs the evaluation package does not know."""
    if not env_id or dataset.adapter is None:
        return None
    from evaluation.api import policy_task_kwargs
    from evaluation.tasks import UnknownTaskError

    try:
        found = policy_task_kwargs(dataset, env_id)
    except UnknownTaskError:
        return None
    return dict(found[0]) if found else None


def _env_spaces(env_id: str | None, env_kwargs: dict | None = None):
    """``(observation_space, action_space)`` of ``gym.make(env_id, **env_kwargs)``; ``(None, None)`` without an id.

    Only the kwargs that shape the spaces are passed (``max_episode_steps`` and the like are left out)."""
    if not env_id:
        return None, None
    import gymnasium as gym

    from .compat import patch_gymnasium_robotics_kitchen

    patch_gymnasium_robotics_kitchen()
    if env_id.startswith(("AdroitHand", "FrankaKitchen")):
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    shaping = {k: v for k, v in (env_kwargs or {}).items() if k in _SPACE_KWARGS}
    env = gym.make(env_id, **shaping)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


#: gym.make kwargs that change an env's observation or action space (recorded by our kitchen datasets).
_SPACE_KWARGS = ("tasks_to_complete",)

_YOEO_ONLY = ("value_steps", "q_steps", "regularizer_weight", "compile_autotune", "compile_losses", "capture")

#: ``--compile-losses`` choices -> ``YOEOConfig.compile_losses``.
_COMPILE_LOSSES = {"auto": "auto", "on": True, "off": False}


def _check_train_options(args: argparse.Namespace) -> None:
    """Refuse options of the other algorithm before anything is loaded."""
    if args.algorithm == "bc":
        given = [f"--{name.replace('_', '-')}" for name in _YOEO_ONLY if getattr(args, name) is not None]
        if given:
            verb = "applies" if len(given) == 1 else "apply"
            raise ValueError(f"{', '.join(given)} {verb} only to --algorithm yoeo; behaviour cloning has one stage "
                             "of --steps")
    elif args.steps is not None:
        raise ValueError("--steps applies to --algorithm bc; YOEO's two stages take --value-steps and --q-steps")


def _resumed_config(args: argparse.Namespace) -> dict | None:
    """With ``--resume`` (and no ``--config``), the run's own configuration: explicit options then change it."""
    if not args.resume or args.config:
        return None
    from .resume import ResumeMismatchError, read_state

    state = read_state(args.out)
    if state.get("algorithm") != args.algorithm:
        raise ResumeMismatchError("algorithm", f"cannot resume {args.out}: it holds a {state.get('algorithm')!r} "
                                               f"run; pass --algorithm {state.get('algorithm')}")
    return state["config"]


def _base_config(args: argparse.Namespace, config_type: Any, default: Any) -> Any:
    """The configuration the options start from: the resumed run's, else ``--config``, else ``default``;
    ``--seed`` applied."""
    saved = _resumed_config(args)
    config = default
    if saved is not None:
        config = config_type.from_dict(saved)
    if args.config:
        config = config_type.from_dict(json.loads(Path(args.config).read_text()))
    if args.seed is not None:
        config.seed = args.seed
    return config


def _bc_config_from_args(args: argparse.Namespace) -> BCConfig:
    config = _base_config(args, BCConfig, BCConfig(seed=0 if args.seed is None else args.seed))
    if args.steps is not None:
        config.steps = args.steps
    if args.snapshot_interval is not None:
        config.snapshot_interval = args.snapshot_interval
    config.validate()
    return config


def _config_from_args(args: argparse.Namespace, dataset_id: str) -> YOEOConfig:
    config = _base_config(args, YOEOConfig,
                          YOEOConfig.for_dataset(dataset_id, seed=0 if args.seed is None else args.seed))
    if args.value_steps is not None:
        config.value.steps = args.value_steps
    if args.q_steps is not None:
        config.action_value.steps = args.q_steps
    if args.regularizer_weight is not None:
        config.action_value.regularizer_weight = args.regularizer_weight
    if args.snapshot_interval is not None:
        config.snapshot_interval = args.snapshot_interval
    if args.compile_autotune is not None:
        config.compile_autotune = args.compile_autotune
    if args.compile_losses is not None:
        config.compile_losses = _COMPILE_LOSSES[args.compile_losses]
    if args.capture is not None:
        config.capture = args.capture
    config.validate()
    return config


def _resume_command(args: argparse.Namespace) -> str:
    """The ``yoeo train`` command that continues the run of ``args``."""
    words = ["yoeo", "train"]
    if args.algorithm != "yoeo":
        words += ["--algorithm", args.algorithm]
    words += ["--dataset", args.dataset, "--out", args.out]
    for option, value in (("--env-id", args.env_id), ("--device", None if args.device == "auto" else args.device),
                          ("--time-limit", args.time_limit)):
        if value is not None:
            words += [option, str(value)]
    return shlex.join([*words, "--resume"])


def _train_limits(args: argparse.Namespace) -> dict:
    limits = {"time_limit_s": args.time_limit, "resume": args.resume, "overwrite": args.overwrite,
              "stop_after_steps": args.stop_after_steps}
    if args.checkpoint_interval is not None:
        limits["checkpoint_interval_s"] = args.checkpoint_interval
    return limits


def _report_stop(args: argparse.Namespace, summary: dict, stop_reason: str, steps: dict) -> None:
    """Add the stop and the resume command to ``summary``; say it on stderr too."""
    command = _resume_command(args)
    summary.update({"status": "stopped", "stop_reason": stop_reason, "steps_done": steps,
                    "resume_command": command})
    why = "the time limit" if stop_reason == "time_limit" else "--stop-after-steps"
    done = ", ".join(f"{stage} {n} steps" for stage, n in steps.items())
    print(f"yoeo train: stopped by {why} ({done}); the resume point is {Path(args.out) / 'resume'}; continue with:\n"
          f"  {command}", file=sys.stderr)


def cmd_train(args: argparse.Namespace) -> int:
    from .resume import ResumeError, RunFinishedError
    from .trainer import train

    _check_train_options(args)
    try:
        return _train(args, train)
    except RunFinishedError as finished:
        print(f"yoeo train: {finished}", file=sys.stderr)
        print(json.dumps({"out": args.out, "algorithm": args.algorithm, "status": "finished"}, indent=2))
        return 0
    except (FileExistsError, ResumeError) as error:
        print(f"yoeo train: error: {error}", file=sys.stderr)
        return 2


def _train(args: argparse.Namespace, train) -> int:
    dataset = _load_dataset(args.dataset, args.download)
    observation_space, action_space = dataset_spaces(dataset, args.env_id)
    if args.algorithm == "bc":
        from .bc import train_bc

        bc = train_bc(dataset, _bc_config_from_args(args), out_dir=args.out, device=args.device,
                      observation_space=observation_space, action_space=action_space,
                      env_id=args.env_id or dataset.env_id, **_train_limits(args))
        summary = {"out": str(bc.out_dir), "algorithm": "bc", "timings": bc.timings}
        if bc.finished:
            summary.update({"status": "finished", "dataset_mse": bc.dataset_mse})
        else:
            _report_stop(args, summary, bc.stop_reason, {"bc": bc.steps_done})
        print(json.dumps(summary, indent=2))
        return 0
    config = _config_from_args(args, dataset.dataset_id)
    result = train(dataset, config, out_dir=args.out, device=args.device,
                   observation_space=observation_space, action_space=action_space,
                   env_id=args.env_id or dataset.env_id, **_train_limits(args))
    summary = {"out": str(result.out_dir), "timings": result.timings}
    if result.finished:
        summary.update({"status": "finished",
                        "stage1_value_vs_mc": result.diagnostics["stage1"]["ensemble_mean"],
                        "stage2_q_vs_mc": result.diagnostics["stage2"]["on_policy_min_q"]})
    else:
        _report_stop(args, summary, result.stop_reason, result.steps)
    print(json.dumps(summary, indent=2, allow_nan=True))
    return 0


def _policy_device(backend: str) -> str:
    """Where a policy evaluated on ``backend`` runs: on warp the simulator's device, else the CPU."""
    from evaluation.api import resolve_backend, warp_devices

    return str(warp_devices()[1]) if resolve_backend(backend) == "warp" else "cpu"


def cmd_evaluate(args: argparse.Namespace) -> int:
    import evaluation

    from .registry import load_policy

    unverified = {"verify_dataset": False} if args.unverified_dataset else {}
    policy = load_policy(args.policy, kind=args.policy_kind, device=_policy_device(args.backend), **unverified)
    task = args.task or policy.env_id
    result = evaluation.evaluate(policy, task, episodes=args.episodes, backend=args.backend, seed=args.seed,
                                 output=args.out)
    print(result.table())
    return 0


#: The pretrained policy the README's main job evaluates (``yoeo quickstart``): YOEO and its BC baseline.
QUICKSTART_POLICY = "yoeo/hopper-medium-gen"


def _baseline_id(policy_id: str) -> str:
    """``org/name[@rev]`` -> ``org/name-bc`` (the BC baseline published beside a YOEO policy, latest revision)."""
    return policy_id.split("@", 1)[0] + "-bc"


def _published_kinds(eval_results: dict | None) -> str:
    """``"; by policy: actor 15.0, nonparametric 20.1"`` from a suite-published revision's per-kind summary."""
    summary = ((eval_results or {}).get("suite") or {}).get("summary") or {}
    kinds = [f"{kind} {stat['mean']:.1f}" for kind, stat in summary.items() if stat.get("mean") is not None]
    return f"; by policy: {', '.join(kinds)}" if len(kinds) > 1 else ""


def cmd_quickstart(args: argparse.Namespace) -> int:
    """Load a pretrained YOEO policy and its behaviour-cloning baseline from the shipped registry, evaluate them on
    the same episodes and print the score table beside the scores the registry recorded."""
    import evaluation

    from .registry import load_policy, locate_policy

    kinds = ["actor", "nonparametric"] if args.nonparametric else ["actor"]
    device = _policy_device(args.backend)
    unverified = {"verify_dataset": False} if args.unverified_dataset else {}
    policies: dict[str, Any] = {f"yoeo-{kind}": load_policy(args.policy, kind=kind, device=device,
                                                            **(unverified if kind == "nonparametric" else {}))
                                for kind in kinds}
    policies["bc"] = load_policy(_baseline_id(args.policy), kind="bc", device=device)
    task = next(iter(policies.values())).env_id
    print(f"[1/2] loaded {args.policy} ({', '.join(kinds)}) and {_baseline_id(args.policy)} for {task}")
    print(f"[2/2] evaluating each for {args.episodes} episodes ({args.backend} backend, seed {args.seed})")
    out = Path(args.out)
    results = evaluation.evaluate_many(policies, task, episodes=args.episodes, backend=args.backend, seed=args.seed,
                                       output=out / "eval_results.json")
    print(evaluation.table(results))
    for policy_id in (args.policy, _baseline_id(args.policy)):
        entry = locate_policy(policy_id).entry  # the place load_policy took it from
        if entry is not None and entry.score_mean is not None:
            published = json.loads(Path(entry.eval_results).read_text()) if entry.eval_results else {}
            print(f"published: {entry.id} ({entry.policy_kind}) scored {entry.score_mean:.1f} +- "
                  f"{entry.score_std or 0.0:.1f} over {entry.episodes} episodes ({published.get('backend')} "
                  f"backend){_published_kinds(published)}")
    print(f"results in {out / 'eval_results.json'}")
    return 0


def cmd_train_demo(args: argparse.Namespace) -> int:
    """Collect a small Hopper-v5 dataset, train a small YOEO on it, evaluate both policies, print the scores."""
    import evaluation

    from .data.synthetic import collect_hopper_dataset
    from .policies import policies_from_learner
    from .trainer import train

    out = Path(args.out)
    print(f"[1/3] collecting {args.transitions} Hopper-v5 transitions with a noisy scripted policy (MuJoCo C)")
    dataset = collect_hopper_dataset(num_steps=args.transitions, seed=args.seed)
    returns = dataset.episode_returns()
    print(f"      {len(dataset)} episodes, mean return {returns.mean():.1f}")
    observation_space, action_space = _env_spaces("Hopper-v5")
    config = YOEOConfig(seed=args.seed)
    config.value.steps, config.action_value.steps = args.steps, args.steps
    config.log_interval = max(1, args.steps // 20)
    print(f"[2/3] training YOEO: {args.steps} stage-1 + {args.steps} stage-2 steps on {args.device}")
    result = train(dataset, config, out_dir=out, device=args.device,
                   observation_space=observation_space, action_space=action_space)
    actor, nonparametric, _ = policies_from_learner(result.learner, dataset, "Hopper-v5",
                                                    observation_space, action_space)
    print(f"[3/3] evaluating both policies for {args.episodes} episodes each ({args.backend} backend)")
    results = evaluation.evaluate_many({"yoeo-actor": actor, "yoeo-nonparametric": nonparametric}, "Hopper-v5",
                                       episodes=args.episodes, backend=args.backend, seed=args.seed,
                                       output=out / "eval_results.json")
    print(evaluation.table(results))
    print(f"data: mean episode return {returns.mean():.1f}; outputs in {out}/ "
          "(checkpoint/, diagnostics.png, stage*_metrics.csv, eval_results.json)")
    return 0


def _add_unverified_dataset_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--unverified-dataset", action="store_true",
                        help="non-parametric policy: accept another generation of its training dataset (same id and "
                             "size, other sha256: generated on another machine), with a warning")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="yoeo", description="YOEO offline RL: train, evaluate, quickstart")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train YOEO (or the behaviour-cloning baseline) on an offline dataset and "
                                      "write a checkpoint directory")
    p.add_argument("--algorithm", default="yoeo", choices=["yoeo", "bc"],
                   help="yoeo (default), or bc: behaviour cloning with YOEO's actor network, the baseline")
    p.add_argument("--dataset", required=True, help="Minari id, D4RL HDF5 path, or synthetic:hopper[:STEPS]")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--env-id", default=None, help="Gymnasium env id (default: the dataset's)")
    p.add_argument("--device", default="auto")
    p.add_argument("--seed", type=int, default=None, help="seed (default 0; with --resume, the run's)")
    p.add_argument("--config", default=None, help="JSON file with a full YOEOConfig (a BCConfig with --algorithm bc)")
    p.add_argument("--steps", type=int, default=None, help="bc: gradient steps (default 1M)")
    p.add_argument("--value-steps", type=int, default=None, help="stage-1 steps (default 1M)")
    p.add_argument("--q-steps", type=int, default=None, help="stage-2 steps (default 1M)")
    p.add_argument("--regularizer-weight", type=float, default=None, help="lambda (default 0.1, 1.0 medium-expert)")
    p.add_argument("--snapshot-interval", type=int, default=None, metavar="STEPS",
                   help="write a float16 policy snapshot every STEPS steps of the last stage (YOEO: stage 2) into "
                        "OUT/snapshots/, for learning curves (yoeo suite-curve); default none")
    p.add_argument("--compile-autotune", default=None, choices=["off", "table", "gemm", "full"],
                   help="yoeo: matmul kernels of the compiled losses (default table: the gemm table of this "
                        "GPU architecture, Triton matmuls with fused epilogues, no benchmarking; BLAS where it has "
                        "none); gemm: Inductor's autotuning (minutes of compilation); full: every kernel tuned; "
                        "off: BLAS only")
    p.add_argument("--compile-losses", default=None, choices=list(_COMPILE_LOSSES),
                   help="yoeo: torch.compile the losses and optimiser steps (default auto: on CUDA, and on the CPU "
                        "for stages of 20k steps or more where a C++ compiler is found); off: the eager steps")
    p.add_argument("--capture", default=None, choices=list(CAPTURE_MODES),
                   help="yoeo: replay each training step from a CUDA graph (default auto: on CUDA); none: launch "
                        "its kernels one by one")
    p.add_argument("--download", action="store_true", help="allow downloading a Minari dataset")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="stop after this many seconds of this call, write the resume point DIR/resume/ and print "
                        "the command that continues the run")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its resume point (same dataset and configuration; only "
                        "the steps, --snapshot-interval and how the steps run (--compile-autotune, "
                        "--compile-losses, --capture) may change)")
    p.add_argument("--overwrite", action="store_true", help="discard an unfinished run in --out and start again")
    p.add_argument("--checkpoint-interval", type=float, default=None, metavar="SECONDS",
                   help="seconds between resume points (default 120)")
    p.add_argument("--stop-after-steps", type=int, default=None, metavar="N",
                   help="stop (as --time-limit does) after N steps of this call")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="evaluate a checkpoint for N episodes")
    p.add_argument("policy", help="training output or checkpoint directory, or a registry id (org/name[@rev])")
    p.add_argument("--task", default=None, help="Gymnasium task id (default: the policy's env)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--backend", default="auto", choices=["auto", "warp", "gymnasium"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy-kind", default="auto", choices=["auto", "actor", "nonparametric", "bc"],
                   help="auto: the kind the registry entry records, else the checkpoint's own (the actor of a "
                        "YOEO checkpoint, the policy of a behaviour-cloning one)")
    _add_unverified_dataset_flag(p)
    p.add_argument("--out", default=None, help="results JSON path")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("quickstart", help="evaluate a pretrained YOEO policy and its BC baseline from the shipped "
                                           "registry (the README's main job; CPU, offline)")
    p.add_argument("--policy", default=QUICKSTART_POLICY, help=f"registry id (default {QUICKSTART_POLICY}); its "
                   "baseline is the same id with -bc")
    p.add_argument("--nonparametric", action="store_true",
                   help="also the non-parametric policy (needs its training dataset; the error says how to make it)")
    _add_unverified_dataset_flag(p)
    p.add_argument("--out", default="runs/quickstart")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--backend", default="gymnasium", choices=["auto", "warp", "gymnasium"])
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_quickstart)

    p = sub.add_parser("train-demo", help="end-to-end demo: make a small Hopper dataset, train a small YOEO, "
                                           "evaluate it (CPU, offline)")
    p.add_argument("--out", default="runs/train-demo")
    p.add_argument("--transitions", type=int, default=5000)
    p.add_argument("--steps", type=int, default=1000, help="gradient steps per stage")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--backend", default="gymnasium", choices=["auto", "warp", "gymnasium"])
    p.add_argument("--device", default="auto")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_train_demo)

    for module in _COMMAND_MODULES:
        importlib.import_module(module).add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, LookupError, CheckpointError) as error:
        print(f"yoeo {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
