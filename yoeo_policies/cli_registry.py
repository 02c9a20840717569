"""``yoeo registry list`` and ``yoeo publish``: the command line of the policy registry."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Callable

from .checkpoint import CheckpointError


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
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip(),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows]
    return "\n".join(lines)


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


def cmd_publish(args: argparse.Namespace) -> int:
    """Publish a checkpoint (optionally evaluated first, or with a results file) as a new registry revision."""
    from .registry import Registry, default_policy_kind, default_registry_dir, load_policy, parse_policy_id

    policy_id = parse_policy_id(args.policy_id)
    if args.evaluate and args.results:
        raise ValueError("give either --evaluate or --results, not both")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    registry = Registry(args.registry or default_registry_dir())
    directory = Path(args.directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"no checkpoint directory {directory}")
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
    entry = registry.publish(directory, policy_id, results, revision=args.revision, policy_kind=kind)
    print(f"published {entry.id} in {registry.root}: {entry.path}")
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
    p.set_defaults(func=_guarded(cmd_publish))
