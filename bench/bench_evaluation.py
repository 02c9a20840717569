"""Wall time of a policy evaluation per task: MuJoCo Warp (K packed policies) vs Gymnasium vector envs.

    python bench/bench_evaluation.py                                    # all locomotion tasks, 100 episodes
    python bench/bench_evaluation.py --tasks hopper --episodes 8 --max-steps 50 --packed 1 4

Warp rows report initialisation (model upload, kernel compile or cache load, graph capture) apart
from the run, the wall time per step of the batch (the batch runs until its longest episode ends) and, measured
in the same process, MuJoCo Warp physics alone at the same number of worlds: "physics ms" along the evaluation's
own trajectories (the same episodes again with every physics launch timed), "physics at rest ms" from the reset
state with zero controls. "overhead" is what the evaluation (policy, observations, rewards, freezing,
bookkeeping) adds to the physics along the trajectories; the first Warp row of a process also pays the kernel
load for that model, and a fused row (``--fuse on``) its compilation (in "init s"). Gymnasium
rows use ``AsyncVectorEnv`` with one worker per CPU core (``--num-envs``). ``--policies linear`` (default) uses
fixed random linear torch policies (``tanh(obs @ W)``), whose Hopper and Walker2d episodes end after a few steps;
``--policies sac`` uses the SAC behaviour actors shipped with the package for the locomotion tasks (the medium and
expert snapshots in turn, mean actions), whose episodes have the lengths trained policies give.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation import evaluate_many  # noqa: E402
from evaluation.tasks import get_task, known_tasks  # noqa: E402
from evaluation.warp_env import NOSLIP_BLOCK_DIM  # noqa: E402

DEFAULT_TASKS = ["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"]
LOCOMOTION = set(DEFAULT_TASKS)


class LinearPolicy:
    """``tanh(obs @ W)`` with a fixed random ``W``; answers in the kind it is asked in."""

    cuda_graph_safe = True  # device ops only once W is on the device

    def __init__(self, obs_dim: int, act_dim: int, seed: int) -> None:
        gen = torch.Generator().manual_seed(seed)
        self.weight = 0.3 * torch.randn(obs_dim, act_dim, generator=gen)
        self._on: dict[torch.device, torch.Tensor] = {}

    def act(self, obs: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        if isinstance(obs, np.ndarray):
            return np.tanh(obs.astype(np.float32) @ self.weight.numpy())
        if obs.device not in self._on:
            self._on[obs.device] = self.weight.to(obs.device)
        return torch.tanh(obs.to(torch.float32) @ self._on[obs.device])


class BehaviourActorPolicy:
    """A shipped SAC behaviour actor's mean action (``tanh`` of the Gaussian's mean), on the device it is asked on."""

    cuda_graph_safe = True

    def __init__(self, env_id: str, role: str) -> None:
        from yoeo_policies.generation.locomotion import SHIPPED_BEHAVIOUR_DIR
        from yoeo_policies.online import load_behaviour

        self.actor = load_behaviour(SHIPPED_BEHAVIOUR_DIR / f"{env_id}-seed0").actor(role)
        self._on: dict[torch.device, torch.nn.Module] = {}

    @torch.no_grad()
    def act(self, obs: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        if isinstance(obs, np.ndarray):
            return self.actor.mode(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        if obs.device not in self._on:
            self._on[obs.device] = self.actor.to(obs.device)
        return self._on[obs.device].mode(obs.to(torch.float32))


def shipped_policies(task, device: str) -> list:
    """The parametric policies of the shipped registry for ``task``'s env on ``device``: YOEO actors and BC (no
    dataset needed)."""
    from yoeo_policies.registry import Registry, load_policy, shipped_registry_dir

    entries = Registry(shipped_registry_dir(), read_only=True).entries(latest_only=True)
    ids = sorted(str(e.id) for e in entries if e.task == task.env_id)
    return [load_policy(i, kind="bc" if i.split("@")[0].endswith("-bc") else "actor", device=device) for i in ids]


def make_policies(kind: str, task, k: int, device: str = "cpu") -> tuple[dict, str]:
    """``k`` policies for ``task`` and what they are: ``linear``, ``sac`` (the SAC behaviour actors of the
    locomotion tasks), ``trained`` (``sac`` for locomotion, the shipped registry's YOEO actors and BC policies
    where it has some for the task, in turn, else ``linear``) or ``shipped`` (the shipped registry's YOEO actors
    and BC policies for every task). Shipped policies are loaded on ``device`` (the others move to the
    observations' device on their first call)."""
    if kind == "shipped":
        shipped = shipped_policies(task, device)
        if not shipped:
            raise SystemExit(f"the shipped registry has no actor or BC policy for {task.env_id}")
        return {f"p{j}": shipped[j % len(shipped)] for j in range(k)}, f"shipped ({len(shipped)})"
    if kind == "trained":
        if task.env_id in LOCOMOTION:
            kind = "sac"
        else:
            shipped = shipped_policies(task, device)
            if shipped:
                return {f"p{j}": shipped[j % len(shipped)] for j in range(k)}, f"shipped ({len(shipped)})"
            kind = "linear"
    if kind == "linear":
        return {f"p{j}": LinearPolicy(task.obs_dim, task.act_dim, j) for j in range(k)}, "linear"
    return {f"p{j}": BehaviourActorPolicy(task.env_id, ("expert", "medium")[j % 2]) for j in range(k)}, "sac"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=DEFAULT_TASKS,
                        help=f"task ids or short names (known: {', '.join(known_tasks())})")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per policy")
    parser.add_argument("--max-steps", type=int, default=None, help="episode limit (default: the task's)")
    parser.add_argument("--packed", type=int, nargs="+", default=[1, 4, 16],
                        help="numbers K of policies packed into one Warp batch")
    parser.add_argument("--backends", nargs="+", default=["warp", "gymnasium"], choices=["warp", "gymnasium"])
    parser.add_argument("--device", default=None, help="Warp device (default: CUDA if available, else cpu)")
    parser.add_argument("--num-envs", type=int, default=None, help="gymnasium sub-envs (default: CPU cores)")
    parser.add_argument("--policies", default="linear", choices=["linear", "sac", "trained", "shipped"],
                        help="random linear policies; the shipped SAC behaviour actors (locomotion only); trained "
                             "ones for every task (SAC actors for locomotion, the shipped registry's YOEO actors and "
                             "BC policies for door and kitchen, linear where there are none); or the shipped "
                             "registry's YOEO actors and BC policies for every task (they stack into one call)")
    parser.add_argument("--stack", nargs="+", default=["on"], choices=["on", "off"],
                        help="warp rows with stackable policies (actor and BC networks of one shape) acting in one "
                             "batched call per step (on, evaluate()'s default) and/or one call per policy (off)")
    parser.add_argument("--step-graph", nargs="+", default=["auto"], choices=["auto", "off"],
                        help="warp rows with the env step captured as one CUDA graph (auto) and/or eager (off)")
    parser.add_argument("--noslip-block-dims", type=int, nargs="+", default=[NOSLIP_BLOCK_DIM],
                        help="warp rows with MuJoCo Warp's no-slip kernel in thread blocks of these sizes (1, the "
                             "warp backend's default; 32, MuJoCo Warp's); matters for the Adroit tasks only")
    parser.add_argument("--fuse", nargs="+", default=["off"], choices=["off", "on"],
                        help="warp rows without and/or with the env step's torch work compiled (fuse_ops)")
    parser.add_argument("--rollout-graph", nargs="+", default=["off"], choices=["on", "off"],
                        help="warp rows with each whole loop step (policies, env step, bookkeeping) recorded as one "
                             "CUDA graph (on) and/or not (off, the default of evaluate() for now)")
    parser.add_argument("--warmup-steps", type=int, default=50,
                        help="an untimed evaluation of this many steps (one policy) per task before the timed warp "
                             "rows, so that the first row does not carry the process's one-time costs (0: none)")
    parser.add_argument("--physics-steps", type=int, default=200,
                        help="env steps of physics alone timed per task and number of worlds")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    args = parser.parse_args(argv)

    rows: list[dict] = []
    physics: dict[str, dict[int, float]] = {}
    torch_device = "cuda" if (args.device or "cuda").startswith("cuda") and torch.cuda.is_available() else "cpu"
    for name in args.tasks:
        task = get_task(name)
        if "warp" in args.backends and args.warmup_steps > 0:
            evaluate_many(make_policies(args.policies, task, 1, torch_device)[0], task, episodes=args.episodes,
                          backend="warp", device=args.device, max_episode_steps=args.warmup_steps, progress=False)
        if "warp" in args.backends:
            variants = [(m, f, r, st, nb) for f in args.fuse for m in args.step_graph for r in args.rollout_graph
                        for st in args.stack for nb in args.noslip_block_dims]
            for mode, fuse, loop, stack, noslip_block in variants:
                for k in args.packed:
                    policies, source = make_policies(args.policies, task, k, torch_device)
                    options = {"device": args.device, "progress": False, "fuse_ops": fuse == "on",
                               "step_graph": None if mode == "auto" else False, "rollout_graph": loop == "on",
                               "stack_policies": stack == "on", "noslip_block_dim": noslip_block}
                    results = evaluate_many(policies, task, episodes=args.episodes, backend="warp",
                                            max_episode_steps=args.max_steps, **options)
                    config = results[0].config
                    graphs = ("rollout graph" if config.get("rollout_graph")
                              else "step graph" if config.get("step_graph") else "")
                    calls = config.get("policy_calls_per_step", k)
                    stacked = f"{calls} policy call{'s' * (calls != 1)}" if calls != k else ""
                    noslip = f"no-slip blocks of {noslip_block}" if len(args.noslip_block_dims) > 1 else ""
                    label = "warp ({})".format(", ".join(
                        x for x in (results[0].device, graphs, "fused" * (fuse == "on"), stacked, noslip) if x))
                    row = _row(task.env_id, label, k, results)
                    row["policy_source"] = source
                    row["capture_errors"] = {key: config[key] for key in ("step_graph_error", "rollout_graph_error")
                                             if config.get(key)}
                    row["noslip_block_dim"] = config["noslip_block_dim"]
                    key = (k * args.episodes, noslip_block)
                    if key not in physics.setdefault(task.env_id, {}):
                        physics[task.env_id][key] = (
                            trajectory_physics_ms(policies, task, args.episodes, args.device, args.max_steps,
                                                  noslip_block),
                            physics_ms(task, key[0], args.device, args.physics_steps, noslip_block))
                    row["physics_ms"], row["physics_at_rest_ms"] = physics[task.env_id][key]
                    row["overhead_pct"] = 100.0 * (row["ms_per_batch_step"] / row["physics_ms"] - 1.0)
                    rows.append(row)
        if "gymnasium" in args.backends:
            policies, source = make_policies(args.policies, task, 1)
            results = evaluate_many(policies, task, episodes=args.episodes, backend="gymnasium",
                                    num_envs=args.num_envs, max_episode_steps=args.max_steps, progress=False)
            rows.append({**_row(task.env_id, f"gymnasium ({results[0].device})", 1, results), "policy_source": source})

    print(_table(rows), flush=True)
    for row in rows:
        for key, error in row.get("capture_errors", {}).items():
            print(f"{row['task']} K={row['policies']} {row['backend']}: {key}: {error}")

    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows, "cpu_count": os.cpu_count(), "warmup_steps": args.warmup_steps},
                                        indent=2) + "\n")


def trajectory_physics_ms(policies: dict, task, episodes: int, device: str | None, max_steps: int | None,
                          noslip_block_dim: int | None = None) -> float:
    """MuJoCo Warp physics time per env step along the evaluation's own trajectories, in ms.

    The physics cost of a step depends on the state (contacts, constraint rows, solver iterations: an Adroit
    hand's no-slip solve takes several times longer while it grasps than at rest), so the evaluation is run once
    more with the env step eager and every physics launch timed (:func:`timed_physics_launches`).
    """
    spans = timed_physics_launches(policies, task, episodes, device, max_steps, noslip_block_dim)
    return sum(spans) / len(spans)


def timed_physics_launches(policies: dict, task, episodes: int, device: str | None,
                           max_steps: int | None, noslip_block_dim: int | None = None) -> list[float]:
    """The evaluation run with the env step eager, returning the ms of each physics launch (one per batch step):
    CUDA events around the launch on CUDA (the step's other work is queued outside them), the wall clock on Warp's
    CPU device."""
    from evaluation.warp_env import WarpBatchEnv

    launch_physics = WarpBatchEnv._physics
    spans: list = []

    def timed(env: WarpBatchEnv) -> None:
        if env.device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            launch_physics(env)
            end.record()
            spans.append((start, end))
        else:
            began = time.perf_counter()
            launch_physics(env)
            spans.append((time.perf_counter() - began) * 1e3)

    WarpBatchEnv._physics = timed  # type: ignore[method-assign]
    try:
        evaluate_many(policies, task, episodes=episodes, backend="warp", device=device, max_episode_steps=max_steps,
                      progress=False, step_graph=False, rollout_graph=False, noslip_block_dim=noslip_block_dim)
    finally:
        WarpBatchEnv._physics = launch_physics  # type: ignore[method-assign]
    if spans and isinstance(spans[0], tuple):
        torch.cuda.synchronize()
        spans = [start.elapsed_time(end) for start, end in spans]
    return spans


def physics_ms(task, worlds: int, device: str | None, steps: int = 200, noslip_block_dim: int | None = None) -> float:
    """MuJoCo Warp physics alone (the env step's substeps, graph-replayed) in ms per env step at ``worlds``, from
    the reset state with zero controls (cheaper than along a trajectory wherever contacts build up)."""
    from evaluation.warp_env import WarpBatchEnv

    env = WarpBatchEnv(task, worlds, device=device, step_graph=False, noslip_block_dim=noslip_block_dim)
    env.reset(seeds=0)
    return physics_launch_ms(env, steps, warmup=5)


def physics_launch_ms(env, steps: int, warmup: int = 1) -> float:
    """Wall ms per physics launch of ``env`` (a :class:`~evaluation.warp_env.WarpBatchEnv`) over ``steps`` launches
    after ``warmup`` untimed ones, from its current state (which advances; the controls stay as they are)."""
    with env.stream_scope():
        for _ in range(warmup):
            env._physics()
        env.synchronize()
        start = time.perf_counter()
        for _ in range(steps):
            env._physics()
        env.synchronize()
    return (time.perf_counter() - start) / steps * 1e3


def _row(task: str, backend: str, k: int, results: list) -> dict:
    timing = results[0].timing
    steps = sum(r.length for res in results for r in res.records)
    batch_steps = max(r.length for res in results for r in res.records)
    return {
        "batch_steps": batch_steps,
        "ms_per_batch_step": timing["run_s"] * 1e3 / batch_steps,
        "task": task,
        "backend": backend,
        "policies": k,
        "episodes": len(results[0].records) * k,
        "env_steps": steps,
        "init_s": timing["init_s"],
        "run_s": timing["run_s"],
        "steps_per_s": steps / timing["run_s"] if timing["run_s"] > 0 else float("nan"),
        "mean_return_p0": results[0].summary["return"]["mean"],
    }


def _table(rows: list[dict]) -> str:
    header = ["task", "policies", "backend", "K", "episodes", "env steps", "init s", "run s", "run s / policy", "steps/s",
              "ms / batch step", "physics ms", "physics at rest ms", "overhead"]
    body = [[r["task"], r.get("policy_source", "-"), r["backend"], str(r["policies"]), str(r["episodes"]), str(r["env_steps"]),
             f"{r['init_s']:.2f}", f"{r['run_s']:.2f}", f"{r['run_s'] / r['policies']:.2f}",
             f"{r['steps_per_s']:.0f}", f"{r['ms_per_batch_step']:.2f}",
             f"{r['physics_ms']:.2f}" if "physics_ms" in r else "-",
             f"{r['physics_at_rest_ms']:.2f}" if "physics_at_rest_ms" in r else "-",
             f"{r['overhead_pct']:.0f}%" if "overhead_pct" in r else "-"] for r in rows]  # fmt: skip
    widths = [max(len(x) for x in col) for col in zip(header, *body)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in body]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
