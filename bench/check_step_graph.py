"""The captured env step computes exactly what the eager step does, and what it saves (CUDA only).

MuJoCo Warp's deterministic mode cannot be captured inside a torch graph (it frees scratch memory
synchronously), and without it float32 atomics make two runs differ slightly. So at every step of a random
rollout the env is stepped from the same state three times: eagerly twice (their difference is the noise
floor) and once from the captured graph, and every output is compared. From step 40 a third of the worlds
are frozen (they must not move), at step 80 a quarter are reset (the graph must survive resets). Then both
variants are timed. Prints one table.

    python bench/check_step_graph.py --tasks hopper halfcheetah walker2d door kitchen --steps 120
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.tasks import get_task  # noqa: E402
from evaluation.warp_env import WarpBatchEnv  # noqa: E402
from yoeo_policies.policies import _leaves  # noqa: E402

FIELDS = ("obs", "reward", "terminated", "truncated", "success", "nonfinite", "overflow")


def _snapshot(env: WarpBatchEnv) -> dict:
    return {"sim": {n: v.clone() for n, v in env._state_views.items()},
            "state": {k: v.clone() for k, v in env.state.items()}, "t": env.t.clone(), "obs": env.obs.clone()}


def _restore(env: WarpBatchEnv, snap: dict) -> None:
    for name, view in env._state_views.items():
        view.copy_(snap["sim"][name])
    for key, value in env.state.items():
        value.copy_(snap["state"][key])
    env.t.copy_(snap["t"])
    env.obs.copy_(snap["obs"])


def _outputs(out) -> dict[str, torch.Tensor]:
    tensors = {name: getattr(out, name).double().clone() for name in FIELDS}
    if out.obs_dict is not None:
        for i, leaf in enumerate(_leaves(out.obs_dict)):
            tensors[f"dict{i}"] = leaf.double().clone()
    return tensors


def _diff(a: dict, b: dict) -> float:
    return max((a[k] - b[k]).abs().max().item() if a[k].numel() else 0.0 for k in a)


def compare(task_name: str, worlds: int, steps: int, fuse_ops: bool = False) -> dict:
    """From the same state at every step: eager vs eager (the float32 noise floor of MuJoCo Warp's atomics)
    and eager vs the captured step. Frozen worlds from step 40, a partial reset at step 80."""
    task = get_task(task_name)
    env = WarpBatchEnv(task, worlds, step_graph=True, fuse_ops=fuse_ops, dict_observations=task.has_dict_observation)
    gen = torch.Generator(device="cuda").manual_seed(0)
    active = torch.ones(worlds, dtype=torch.bool, device="cuda")
    env.reset(seeds=0)
    noise = graph = 0.0
    frozen_changed = 0.0
    for step in range(steps):
        if step == 40:
            active[::3] = False
        if step == 80:
            mask = torch.zeros(worlds, dtype=torch.bool)
            mask[1::4] = True
            env.reset(seeds=1000, mask=mask)
        action = torch.rand(worlds, task.act_dim, device="cuda", generator=gen) * 2 - 1
        with env.stream_scope():  # the env's own stream, as env.step uses (Warp and torch ordered on it)
            snap = _snapshot(env)
            first = _outputs(env._step_body(action, active, env._physics))
            _restore(env, snap)
            second = _outputs(env._step_body(action, active, env._physics))
            _restore(env, snap)
        captured = _outputs(env.step(action, active))
        env.synchronize()
        noise, graph = max(noise, _diff(first, second)), max(graph, _diff(first, captured))
        frozen = ~active
        frozen_changed = max(frozen_changed, (env.sim.qpos[frozen].double() - snap["sim"]["qpos"][frozen].double())
                             .abs().max().item() if frozen.any() else 0.0)
    return {"task": task.env_id, "captured": env.uses_step_graph, "error": env.step_graph_error,
            "eager_vs_eager": noise, "eager_vs_captured": graph, "frozen_worlds_moved": frozen_changed}


def time_step(task_name: str, worlds: int, steps: int, step_graph: bool, fuse_ops: bool = False) -> tuple[float, bool]:
    task = get_task(task_name)
    env = WarpBatchEnv(task, worlds, step_graph=step_graph, fuse_ops=fuse_ops)
    env.reset(seeds=0)
    action = torch.zeros(worlds, task.act_dim, device=env.device)
    for _ in range(5):
        env.step(action)
    env.synchronize()
    start = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    env.synchronize()
    return (time.perf_counter() - start) / steps * 1e3, env.uses_step_graph


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["hopper", "halfcheetah", "walker2d"])
    parser.add_argument("--worlds", type=int, default=100)
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--timed-steps", type=int, default=200)
    parser.add_argument("--fuse", action="store_true",
                        help="check the captured step of an env whose torch work is compiled (fuse_ops), and time it "
                             "against the unfused eager step")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    rows = []
    for name in args.tasks:
        row = compare(name, args.worlds, args.steps, args.fuse)
        row["eager_ms"], _ = time_step(name, args.worlds, args.timed_steps, False)
        row["graph_ms"], row["timed_captured"] = time_step(name, args.worlds, args.timed_steps, True, args.fuse)
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(f"\nCaptured env step vs eager, {args.worlds} worlds, {torch.cuda.get_device_name()}\n")
    print("| task | captured | max diff eager vs eager | eager vs captured | frozen moved | eager ms/step |"
          " captured ms/step |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['captured']} | {r['eager_vs_eager']:.3g} | {r['eager_vs_captured']:.3g} | "
              f"{r['frozen_worlds_moved']:.3g} | {r['eager_ms']:.2f} | {r['graph_ms']:.2f} |"
              + (f" {(r['error'] or '')[:120]}" if r["error"] else ""))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
