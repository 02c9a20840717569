"""``yoeo serve``, ``yoeo submit``, ``yoeo jobs``, ``yoeo job`` and ``yoeo cancel``: the evaluation service and its
client."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from evaluation.service.jobs import POLICY_KINDS


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add the service's sub-commands to the ``yoeo`` parser."""
    from evaluation.service.server import DEFAULT_HOST, DEFAULT_PORT, EXECUTORS

    p = sub.add_parser("serve", help="run the evaluation service (HTTP JSON API, jobs kept in SQLite)")
    p.add_argument("--host", default=DEFAULT_HOST, help="address to bind (another than loopback needs --token)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT)
    p.add_argument("--db", default=None, help="job database (default $YOEO_SERVICE_DB or the user cache)")
    p.add_argument("--executor", default="inprocess", choices=EXECUTORS, help="where evaluations run")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--ray-actors", type=int, default=None,
                   help="Ray actors (default: one per GPU, else one per CPU)")
    p.add_argument("--token", default=None, help="Bearer token clients must send (default $YOEO_SERVICE_TOKEN)")
    p.add_argument("--max-batch", type=int, default=8, help="most same-task jobs packed into one batch")
    p.add_argument("--batch-window", type=float, default=0.25,
                   help="seconds a queued job waits for others to pack with")
    p.add_argument("--registry-dir", default=None, help="user registry (default $YOEO_REGISTRY_DIR or the cache)")
    p.add_argument("--num-envs", type=int, default=None, help="gymnasium backend: sub-envs per evaluation")
    p.add_argument("--vectorization", default=None, choices=["async", "sync"],
                   help="gymnasium backend: sub-envs in worker processes (async, default) or in-process (sync)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.set_defaults(func=cmd_serve)

    def client_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--url", default=None, help="service URL (default $YOEO_SERVICE_URL or http://127.0.0.1:8765)")
        p.add_argument("--token", default=None, help="Bearer token (default $YOEO_SERVICE_TOKEN)")

    p = sub.add_parser("submit", help="submit an evaluation job to the service")
    p.add_argument("policy", help="registry id (org/name[@revision]) or checkpoint directory")
    p.add_argument("--task", required=True, help="Gymnasium id or short name (hopper, door, ...)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--backend", default="auto", choices=["auto", "warp", "gymnasium"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy-kind", default="auto", choices=list(POLICY_KINDS))
    p.add_argument("--max-episode-steps", type=int, default=None, help="shorter episodes (scores not comparable)")
    p.add_argument("--publish", action="store_true", help="attach the results to the policy's registry entry")
    p.add_argument("--wait", action="store_true", help="wait for the job and print its result")
    client_args(p)
    p.set_defaults(func=cmd_submit)

    p = sub.add_parser("jobs", help="list the service's jobs")
    p.add_argument("--state", default=None, choices=["queued", "running", "done", "failed", "cancelled"])
    p.add_argument("--limit", type=int, default=None, help="only the latest N")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    client_args(p)
    p.set_defaults(func=cmd_jobs)

    p = sub.add_parser("job", help="show one job: progress, result, history (JSON)")
    p.add_argument("id")
    client_args(p)
    p.set_defaults(func=cmd_job)

    p = sub.add_parser("cancel", help="cancel a queued or running job")
    p.add_argument("id")
    client_args(p)
    p.set_defaults(func=cmd_cancel)


def cmd_serve(args: argparse.Namespace) -> int:
    from evaluation.service.server import serve
    from evaluation.service.store import StoreLockedError

    options = {k: v for k, v in (("num_envs", args.num_envs), ("vectorization", args.vectorization)) if v is not None}
    try:
        serve(host=args.host, port=args.port, db=args.db, executor=args.executor, address=args.address,
              token=args.token, max_batch=args.max_batch, batch_window=args.batch_window,
              registry_dir=args.registry_dir, options=options, num_actors=args.ray_actors, log_level=args.log_level)
    except (StoreLockedError, RuntimeError) as error:
        print(f"yoeo serve: error: {error}", file=sys.stderr)
        return 1
    return 0


def _client(args: argparse.Namespace):
    from evaluation.service.client import ServiceClient

    return ServiceClient(args.url, args.token)


def _run_client(args: argparse.Namespace, action) -> int:
    from evaluation.service.client import ServiceError

    try:
        return action(_client(args))
    except (ServiceError, TimeoutError) as error:
        print(f"yoeo {args.command}: error: {error}", file=sys.stderr)
        return 1


def cmd_submit(args: argparse.Namespace) -> int:
    policy = args.policy
    if Path(policy).exists():
        policy = str(Path(policy).resolve())  # the service may run in another working directory

    def action(client) -> int:
        job = client.submit(policy, args.task, args.episodes, backend=args.backend, seed=args.seed,
                            policy_kind=args.policy_kind, publish=args.publish,
                            max_episode_steps=args.max_episode_steps)
        if not args.wait:
            print(json.dumps(job, indent=2))
            return 0
        print(f"job {job['id']} queued; waiting", file=sys.stderr)
        job = client.wait(job["id"])
        print(format_result(job))
        return 0 if job["state"] == "done" else 1

    return _run_client(args, action)


def cmd_jobs(args: argparse.Namespace) -> int:
    def action(client) -> int:
        jobs = client.jobs(state=args.state, limit=args.limit)
        print(json.dumps(jobs, indent=2) if args.json else format_jobs(jobs))
        return 0

    return _run_client(args, action)


def cmd_job(args: argparse.Namespace) -> int:
    def action(client) -> int:
        print(json.dumps(client.job(args.id), indent=2))
        return 0

    return _run_client(args, action)


def cmd_cancel(args: argparse.Namespace) -> int:
    def action(client) -> int:
        job = client.cancel(args.id)
        print(f"job {job['id']}: {job['state']}" + (" (cancel requested)" if job["cancel_requested"] else ""))
        return 0

    return _run_client(args, action)


def format_jobs(jobs: list[dict[str, Any]]) -> str:
    """One line per job: id, state, task, episodes done, batch size, policy."""
    if not jobs:
        return "(no jobs)"
    header = ["id", "state", "task", "backend", "progress", "batch", "attempt", "policy"]
    rows = [[j["id"], j["state"], j["spec"]["task"], j["spec"]["backend"],
             f"{j['progress']['episodes_done']}/{j['progress']['episodes_total']}",
             str(j["batch_size"] or "-"), str(j["attempt"]), j["spec"]["policy"]] for j in jobs]
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def format_result(job: dict[str, Any]) -> str:
    """A finished job's outcome: return and normalised scores, or the error."""
    head = f"job {job['id']} {job['state']}: {job['spec']['policy']} on {job['spec']['task']}"
    if job["state"] != "done":
        return f"{head}: {job['error']}"
    summary = job["result"]["summary"]
    ret = summary["return"]
    lines = [head, f"episodes {summary['episodes']}, return {ret['mean']:.1f} (std {ret['std']:.1f})"]
    for name, block in summary["scores"].items():
        lines.append(f"{name} score {block['mean']:.1f} (std {block['std']:.1f})")
    if job.get("publish_status"):
        lines.append(f"publish: {job['publish_status']}")
    return "\n".join(lines)
