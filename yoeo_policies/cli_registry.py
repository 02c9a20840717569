"""``yoeo registry list``, ``size``, ``prune`` and ``yoeo publish``: the command line of the policy registry."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

from .checkpoint import STORAGE_DTYPES, CheckpointError
from .text_table import text_table


def _registry_errors() -> tuple[type[BaseException], ...]:
    from .registry import PolicyNotFoundError, RegistryError

    return (RegistryError, CheckpointError, PolicyNotFoundError)


def _guarded(command: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Report registry and checkpoint errors as ``yoeo CMD: error: ...`` with exit status 2 (``main`` reports
    ValueError and the file errors the same way)."""

    def run(args: argparse.Namespace) -> int:
        try:
            return command(args)
        except _registry_errors() as error:
            print(f"yoeo {args.command}: error: {error}", file=sys.stderr)
            return 2

    run.__doc__ = command.__doc__
    return run


def _score(entry: Any) -> str:
    if entry.score_mean is None:
        return "-"
    sem = f" ± {entry.score_sem:.1f}" if entry.score_sem is not None else ""
    return f"{entry.score_mean:.1f}{sem}"


def format_entries(entries: list[Any]) -> str:
    """The ``yoeo registry list`` table: id, task, dataset, D4RL normalised score (mean ± SEM), episodes, date."""
    if not entries:
        return "(no published policies)"
    header = ["id", "task", "dataset", "d4rl score", "episodes", "date", "registry"]
    rows = [[f"{entry.id}{' (latest)' if entry.latest else ''}", entry.task or "-", entry.dataset or "-",
             _score(entry), "-" if entry.episodes is None else str(entry.episodes), entry.date or "-",
             str(entry.registry)] for entry in entries]
    return "\n".join(text_table(header, rows))


def cmd_registry_list(args: argparse.Namespace) -> int:
    """Print every published revision of the user registry and of the shipped one."""
    from .registry import Registry, default_registry_dir, shipped_registry_dir

    registries = [Registry(args.registry or default_registry_dir())]
    if not args.no_shipped:
        registries.append(Registry(shipped_registry_dir(), read_only=True))
    entries = [entry for registry in registries for entry in registry.entries(latest_only=args.latest)]
    if args.json:
        print(json.dumps([entry.to_dict() for entry in entries], indent=2))
    else:
        print(format_entries(entries))
    return 0


def cmd_registry_size(args: argparse.Namespace) -> int:
    """Print the bytes of a registry root (default: the shipped one, against its 30 MB budget); exit status 1
    when it is over the budget."""
    from .registry import SHIPPED_REGISTRY_BUDGET_BYTES, registry_size, shipped_registry_dir

    root = Path(args.registry) if args.registry else shipped_registry_dir()
    if args.budget_mb is not None:
        if not args.budget_mb > 0:
            raise ValueError(f"--budget-mb must be > 0, got {args.budget_mb}")
        budget: int | None = int(round(args.budget_mb * 1e6))
    else:
        budget = None if args.registry else SHIPPED_REGISTRY_BUDGET_BYTES
    size = registry_size(root)
    if args.json:
        print(json.dumps({**size.to_dict(), "budget_bytes": budget,
                          "within_budget": None if budget is None else size.within(budget)}, indent=2))
    else:
        print(size.table(budget))
    return 0 if budget is None or size.within(budget) else 1


def cmd_registry_prune(args: argparse.Namespace) -> int:
    """Remove all but the newest ``--keep`` revisions of the named policies (default: all) of a registry."""
    from .registry import Registry

    registry = Registry(args.registry)
    removed = registry.prune(args.ids or None, keep=args.keep, dry_run=args.dry_run)
    for policy_id in removed:
        print(f"{'would remove' if args.dry_run else 'removed'} {policy_id}")
    print(f"{len(removed)} revision(s) {'would be removed' if args.dry_run else 'removed'}; every policy keeps its "
          "latest revision")
    return 0


def cmd_registry_report(args: argparse.Namespace) -> int:
    """Print the registry's results table (the suite report's columns) and write its Markdown, PNG and JSON."""
    from .registry_report import build_registry_report
    from .suite_report import write_report

    report = build_registry_report(args.registry)
    print(report.markdown(), end="")
    for path in write_report(report, args.out_md, args.out_png, args.out_json):
        print(f"wrote {path}", file=sys.stderr)
    return 0


def cmd_registry_evaluate(args: argparse.Namespace) -> int:
    """Evaluate the registry's published policies again and print each new score beside the recorded one."""
    from .registry_eval import rescore_registry

    report = rescore_registry(args.registry, kinds=args.kinds, tasks=args.tasks, ids=args.ids,
                              episodes=args.episodes, backend=args.backend, seed=args.seed, device=args.device,
                              progress=not args.no_progress)
    print(report.table())
    if args.out_json:
        report.save(args.out_json)
        print(f"wrote {args.out_json}", file=sys.stderr)
    return 0


def _slim_modules(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [name.strip() for name in text.split(",") if name.strip()]
    if not names:
        raise ValueError("--slim-modules needs network names, e.g. q,actor or actor")
    return names


def cmd_publish(args: argparse.Namespace) -> int:
    """Publish a checkpoint (optionally evaluated first, or with a results file) as a new registry revision."""
    from .registry import Registry, default_registry_dir, parse_policy_id

    policy_id = parse_policy_id(args.policy_id)
    if args.evaluate and args.results:
        raise ValueError("give either --evaluate or --results, not both")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.slim_modules is not None and not args.slim:
        raise ValueError("--slim-modules chooses the networks of a slim revision; pass --slim with it")
    modules = _slim_modules(args.slim_modules)
    if args.storage_dtype != "float32" and not args.slim:
        raise ValueError(f"--storage-dtype {args.storage_dtype} stores a slim revision; pass --slim with it")
    if args.storage_dtype != "float32" and args.results:
        raise ValueError(f"--results holds scores of the checkpoint's float32 weights, which do not hold for its "
                         f"{args.storage_dtype} copy; use --evaluate, which scores the copy it publishes")
    registry = Registry(args.registry or default_registry_dir())
    directory = Path(args.directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"no checkpoint directory {directory}")
    with contextlib.ExitStack() as stack:
        if args.storage_dtype != "float32":  # the rounded copy is what gets scored and published
            from .checkpoint import slim_checkpoint

            copy = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="yoeo-publish-"))) / "checkpoint"
            directory = slim_checkpoint(directory, copy, modules=modules, storage_dtype=args.storage_dtype)
        return _publish(args, registry, directory, policy_id, modules)


def _publish(args: argparse.Namespace, registry: Any, directory: Path, policy_id: Any,
             modules: list[str] | None) -> int:
    from .registry import default_policy_kind, load_policy

    kind = args.policy_kind
    results: Any = None
    if args.evaluate:
        import evaluation

        kind = kind or default_policy_kind(directory)
        policy = load_policy(directory, kind=kind)
        task = evaluation.get_task(args.task).env_id if args.task else policy.env_id
        if not task:
            raise ValueError(f"the checkpoint in {directory} records no environment; pass --task")
        if policy.env_id and task != policy.env_id:
            raise ValueError(f"--task {task} is not the checkpoint's environment {policy.env_id}; the registry "
                             "keeps scores on the checkpoint's own task")
        named = {f"{policy_id.repo_id} ({kind})": policy}
        results = evaluation.evaluate_many(named, task, episodes=args.episodes, backend=args.backend,
                                           seed=args.seed)[0]
        print(results.table())
    elif args.results:
        path = Path(args.results)
        try:
            results = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} is not valid JSON: {exc}") from exc
    entry = registry.publish(directory, policy_id, results, revision=args.revision, policy_kind=kind,
                             slim=args.slim, modules=modules, storage_dtype=args.storage_dtype)
    print(f"published {entry.id} in {registry.root}: {entry.path}")
    if entry.contents is not None:
        held = ", ".join(entry.contents.get("modules") or [])
        lacks = ", ".join(entry.contents.get("omitted") or []) or "nothing"
        weight = sum(path.stat().st_size for path in entry.path.iterdir() if path.is_file())
        print(f"{'slim' if entry.slim else 'full'} checkpoint: holds {held}, lacks {lacks}; {weight:,} bytes")
    if entry.score_mean is not None:
        print(f"d4rl normalised score {_score(entry)} over {entry.episodes} episodes ({entry.task})")
    return 0


def add_commands(subparsers: Any) -> None:
    """Add ``registry list`` and ``publish`` to the ``yoeo`` parser's sub-commands."""
    p = subparsers.add_parser("registry", help="inspect the policy registry")
    commands = p.add_subparsers(dest="registry_command", required=True)
    q = commands.add_parser("list", help="table of published policies: id, task, dataset, score, episodes, date")
    q.add_argument("--registry", default=None,
                   help="registry directory (default $YOEO_REGISTRY_DIR, else ~/.cache/yoeo-policies/registry)")
    q.add_argument("--latest", action="store_true", help="only each policy's latest revision")
    q.add_argument("--no-shipped", action="store_true", help="leave out the registry shipped with the package")
    q.add_argument("--json", action="store_true", help="print the entries as JSON instead of a table")
    q.set_defaults(func=_guarded(cmd_registry_list))
    q = commands.add_parser("size", help="bytes of a registry root (default: the shipped one, against its budget)")
    q.add_argument("--registry", default=None, help="registry directory to measure (default: the shipped registry, "
                   "yoeo_policies/pretrained/)")
    q.add_argument("--budget-mb", type=float, default=None,
                   help="fail (exit status 1) when the root holds this many MB (10^6 bytes) or more (default: 30 "
                        "for the shipped registry, no budget for --registry)")
    q.add_argument("--json", action="store_true", help="print the sizes as JSON")
    q.set_defaults(func=_guarded(cmd_registry_size))
    q = commands.add_parser(
        "report", help="per dataset: data, BC, YOEO pi_phi and pi~ of the latest suite-published revisions",
        description="The results table of a registry, with the columns of yoeo suite-report (the data's own score, "
                    "BC, YOEO pi_phi and pi~ as mean ± std over the published training seeds, the paper's Table 1) "
                    "from the latest revision of every policy published by yoeo suite-publish; a Markdown table, "
                    "a bar chart and JSON.")
    q.add_argument("--registry", default=None, help="registry directory (default: the shipped registry)")
    q.add_argument("--out-md", default=None, help="write the Markdown table here")
    q.add_argument("--out-png", default=None, help="write the bar chart (PNG) here")
    q.add_argument("--out-json", default=None, help="write the aggregate as JSON here")
    q.set_defaults(func=_guarded(cmd_registry_report))
    q = commands.add_parser(
        "evaluate", help="score the latest suite-published revisions again, beside the scores they record",
        description="Evaluate the given policy kinds of the latest revision of every policy published by yoeo "
                    "suite-publish (the policies of one task in one batch) and print each new D4RL-normalised "
                    "score beside the one the revision records for its published seed.")
    q.add_argument("--registry", default=None, help="registry directory (default: the shipped registry)")
    q.add_argument("--kinds", nargs="+", default=["actor", "bc"], choices=["actor", "nonparametric", "bc"],
                   help="policy kinds to evaluate (default: actor bc; nonparametric needs each dataset)")
    q.add_argument("--tasks", nargs="+", default=None, help="only the policies of these tasks")
    q.add_argument("--ids", nargs="+", default=None, help="only these ids (org/name)")
    q.add_argument("--episodes", type=int, default=100)
    q.add_argument("--backend", default="auto", choices=["auto", "warp", "gymnasium"])
    q.add_argument("--seed", type=int, default=0, help="episode i resets with seed + i")
    q.add_argument("--device", default=None, help="Warp device (default: CUDA if available, else cpu)")
    q.add_argument("--out-json", default=None, help="write the rows as JSON here")
    q.add_argument("--no-progress", action="store_true")
    q.set_defaults(func=_guarded(cmd_registry_evaluate))
    q = commands.add_parser("prune", help="remove superseded revisions (all but each policy's newest) from a registry")
    q.add_argument("--registry", required=True,
                   help="registry directory to prune (the shipped one is yoeo_policies/pretrained/ in a checkout)")
    q.add_argument("ids", nargs="*", help="policy ids (org/name) to prune (default: every policy)")
    q.add_argument("--keep", type=int, default=1, help="newest revisions to keep per policy (>= 1; default 1)")
    q.add_argument("--dry-run", action="store_true", help="list what would be removed, remove nothing")
    q.set_defaults(func=_guarded(cmd_registry_prune))

    p = subparsers.add_parser("publish", help="publish a checkpoint (with its scores) as a new registry revision")
    p.add_argument("directory", help="training output or checkpoint directory")
    p.add_argument("--id", dest="policy_id", required=True, help="policy id org/name")
    p.add_argument("--revision", default=None, help="revision name (default: the next rN)")
    p.add_argument("--registry", default=None,
                   help="registry directory (default $YOEO_REGISTRY_DIR, else ~/.cache/yoeo-policies/registry)")
    p.add_argument("--evaluate", action="store_true", help="evaluate the policy first and attach the results")
    p.add_argument("--results", default=None, help="attach this eval results JSON (from yoeo evaluate --out)")
    p.add_argument("--episodes", type=int, default=100, help="episodes for --evaluate")
    p.add_argument("--backend", default="auto", choices=["auto", "warp", "gymnasium"], help="for --evaluate")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed: episode i resets with seed + i")
    p.add_argument("--task", default=None, help="task for --evaluate (default: the checkpoint's env)")
    p.add_argument("--policy-kind", default=None, choices=["actor", "nonparametric", "bc"],
                   help="the policy that is evaluated and that load_policy(kind='auto') gives (default: actor for "
                        "a YOEO checkpoint, bc for a behaviour-cloning one)")
    p.add_argument("--slim", action="store_true",
                   help="publish only what the policies need: YOEO's q and actor networks without the value "
                        "ensemble and optimiser state (~2 MB instead of ~9 MB for Adroit sizes); BC without "
                        "optimiser state (a BC checkpoint without it is published unchanged)")
    p.add_argument("--slim-modules", default=None,
                   help="with --slim, for YOEO: comma-separated networks to keep, among q and actor (default "
                        "q,actor; 'actor' for an actor-only revision)")
    p.add_argument("--storage-dtype", default="float32", choices=list(STORAGE_DTYPES),
                   help="with --slim: float16 stores the networks in half precision (half the size, loaded as "
                        "float32); --evaluate then scores the float16 copy that is published")
    p.set_defaults(func=_guarded(cmd_publish))
