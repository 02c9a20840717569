"""``yoeo suite-evaluate``, ``yoeo suite-report``, ``yoeo suite-curve`` and ``yoeo suite-publish``: evaluate a
``yoeo train-suite`` directory, aggregate it per dataset next to the paper's Table 1, draw its learning curves, and
publish its policies."""

from __future__ import annotations

import argparse
import sys

from .checkpoint import STORAGE_DTYPES
from .suite_eval import SuiteEvalError


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register ``suite-evaluate``, ``suite-report``, ``suite-curve`` and ``suite-publish``."""
    p = subparsers.add_parser(
        "suite-evaluate", help="evaluate every finished run of a train-suite directory (actor, non-parametric, BC)",
        description="Evaluate YOEO's actor and non-parametric policy and BC's policy of every finished run of a "
                    "yoeo train-suite directory, all policies of a task in one evaluate_many call (one MuJoCo "
                    "Warp batch on the warp backend); writes OUT/<run>/eval/<policy>.json and skips policies "
                    "already evaluated with the same options.")
    p.add_argument("out", help="the train-suite directory (holding suite.json)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--backend", default="auto", choices=["auto", "warp", "gymnasium"])
    p.add_argument("--device", default="auto", help="policy device (on warp also the simulation's): auto, cpu, cuda:N")
    p.add_argument("--seed", type=int, default=0, help="episode i resets with seed + i")
    p.add_argument("--runs", nargs="+", default=None, metavar="NAME", help="only these runs (each must be finished)")
    p.add_argument("--force", action="store_true", help="evaluate again what was evaluated with the same options")
    p.add_argument("--max-episode-steps", type=int, default=None,
                   help="shorter episodes for a quick look (scores then not comparable with D4RL's)")
    p.add_argument("--dataset", action="append", default=[], metavar="OLD=NEW",
                   help="load dataset spec NEW where the plan recorded OLD (repeatable), e.g. a pack moved elsewhere")
    p.add_argument("--num-envs", type=int, default=None, help="gymnasium backend: sub-environments")
    p.add_argument("--storage-dtype", default="float32", choices=list(STORAGE_DTYPES),
                   help="float16: evaluate each run's float16 slim copy (cut into OUT/<run>/checkpoint-float16, "
                        "results in eval-float16/), for suite-publish --slim --storage-dtype float16")
    p.add_argument("--snapshots", action="store_true",
                   help="also evaluate the policy snapshots the runs wrote during training (snapshot_interval), "
                        "packed with their task's policies; results in OUT/<run>/snapshot-eval/, for suite-curve")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_suite_evaluate)

    p = subparsers.add_parser(
        "suite-report", help="aggregate a suite's evaluations per dataset next to the paper's Table 1",
        description="Per dataset: the data's own D4RL-normalised score, BC, YOEO pi_phi and YOEO pi~ (mean ± std "
                    "over seeds, n seeds) and the paper's Table 1 numbers; a Markdown table and a bar chart.")
    p.add_argument("out", nargs="+", help="the train-suite directory (evaluated by yoeo suite-evaluate); several "
                                          "are aggregated together")
    p.add_argument("--out-md", default=None, help="write the Markdown table here")
    p.add_argument("--out-png", default=None, help="write the bar chart (PNG) here")
    p.add_argument("--out-json", default=None, help="write the aggregate as JSON here")
    p.add_argument("--storage-dtype", default="float32", choices=list(STORAGE_DTYPES),
                   help="float16: the scores of the runs' float16 slim copies (yoeo suite-evaluate --storage-dtype "
                        "float16), as suite-publish --slim --storage-dtype float16 ships them")
    p.set_defaults(func=cmd_suite_report)

    p = subparsers.add_parser(
        "suite-curve", help="learning curves: each policy's score against its training steps, and where it stops",
        description="For every finished run: the scores of its evaluated snapshots (yoeo suite-evaluate "
                    "--snapshots) and of its final checkpoint against the steps of its last stage (YOEO: stage "
                    "2), the best score and the first step within two standard errors of it; a table, JSON and "
                    "a plot (PNG). With several seeds of a dataset (--include-json adds those of other suites), "
                    "their mean ± std at the steps they share and of their final checkpoints.")
    p.add_argument("out", nargs="+", help="train-suite directories")
    p.add_argument("--storage-dtype", default="float32", choices=list(STORAGE_DTYPES),
                   help="whose final evaluations end each curve: float16 (the float16 copies, scored as the "
                        "float16 snapshots are) or float32")
    p.add_argument("--out-json", default=None, help="write the curves as JSON here")
    p.add_argument("--out-png", default=None, help="write the plot (PNG) here")
    p.add_argument("--include-json", nargs="+", default=[], metavar="FILE",
                   help="also the curves of earlier --out-json files (seeds trained in other suites); a curve of the "
                        "same suite, run and policy appears once, the suites' own first")
    p.add_argument("--runs", nargs="+", default=None, metavar="NAME",
                   help="only the suites' runs of these names (e.g. to leave an ablation run out of the seeds)")
    p.set_defaults(func=cmd_suite_curve)

    p = subparsers.add_parser(
        "suite-publish", help="publish a suite's evaluated YOEO and BC policies, one id each per dataset",
        description="Publish ORG/<dataset>-gen (YOEO, default policy: non-parametric) and ORG/<dataset>-gen-bc "
                    "per evaluated dataset: the lowest training seed's checkpoint, with its eval_results.json and "
                    "every seed's scores in the model card.")
    p.add_argument("out", nargs="+", help="the train-suite directory (evaluated by yoeo suite-evaluate); several "
                   "publish their seeds of a dataset together (their directory names must differ)")
    p.add_argument("--registry", required=True, help="registry root to publish into")
    p.add_argument("--org", default="yoeo", help="organisation part of the ids (default yoeo)")
    p.add_argument("--slim", action="store_true", help="publish slim checkpoints (no value ensemble/optimiser state)")
    p.add_argument("--runs", nargs="+", default=None, metavar="NAME", help="only these runs")
    p.add_argument("--storage-dtype", default="float32", choices=list(STORAGE_DTYPES),
                   help="with --slim: float16 publishes each run's float16 copy (half the size) with that copy's "
                        "own evaluations (yoeo suite-evaluate --storage-dtype float16)")
    p.add_argument("--merge-seeds-from", nargs="+", default=[], metavar="ID[@REV]",
                   help="earlier revisions of ids this suite publishes (e.g. yoeo/hopper-medium-gen@r3; without @REV "
                        "the latest) whose training seeds, trained in another session, join this suite's in the new "
                        "revision's scores, mean and model card")
    p.set_defaults(func=cmd_suite_publish)


def _overrides(pairs: list[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        old, sep, new = pair.partition("=")
        if not sep or not old or not new:
            raise SuiteEvalError(f"--dataset takes OLD=NEW (the recorded spec and the one to load), got {pair!r}")
        out[old] = new
    return out


def cmd_suite_evaluate(args: argparse.Namespace) -> int:
    from .suite_eval import evaluate_suite

    result = evaluate_suite(args.out, episodes=args.episodes, backend=args.backend, device=args.device,
                            seed=args.seed, runs=args.runs, force=args.force, max_episode_steps=args.max_episode_steps,
                            dataset_overrides=_overrides(args.dataset), num_envs=args.num_envs,
                            progress=not args.no_progress, storage_dtype=args.storage_dtype,
                            snapshots=args.snapshots)
    print(result.table())
    where = "eval" if args.storage_dtype == "float32" else f"eval-{args.storage_dtype}"
    print(f"{len(result.evaluated)} evaluated, {len(result.skipped)} already done (--force evaluates them again); "
          f"results in {args.out}/<run>/{where}/")
    return 0


def cmd_suite_report(args: argparse.Namespace) -> int:
    from .suite_report import build_report, write_report

    report = build_report(args.out, storage_dtype=args.storage_dtype)
    print(report.markdown(), end="")
    for path in write_report(report, args.out_md, args.out_png, args.out_json):
        print(f"wrote {path}", file=sys.stderr)
    return 0


def cmd_suite_curve(args: argparse.Namespace) -> int:
    from .suite_curve import build_curves, write_curves

    curves = build_curves(args.out, storage_dtype=args.storage_dtype, include_json=args.include_json, runs=args.runs)
    print(curves.table())
    for path in write_curves(curves, args.out_json, args.out_png):
        print(f"wrote {path}", file=sys.stderr)
    return 0


def cmd_suite_publish(args: argparse.Namespace) -> int:
    from .suite_publish import publish_suite, published_table

    published = publish_suite(args.out, args.registry, org=args.org, slim=args.slim, runs=args.runs,
                              storage_dtype=args.storage_dtype, merge_seeds_from=args.merge_seeds_from)
    print(published_table(published))
    return 0
