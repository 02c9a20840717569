"""Where a batched env step's physics time goes on MuJoCo Warp: its kernels at rest and along a policy's episodes.

The physics of a step (``frame_skip`` substeps, one captured graph) is profiled with the torch profiler at the reset
state with zero controls, and again after a shipped policy has driven every world for ``--steps`` env steps (the
Adroit hands then grasp: more contacts, more solver work). It prints, for each state, the kernel time per env step
and the costliest kernels, and groups them by MuJoCo Warp stage (collision, constraint, solver, no-slip, smooth
dynamics, other) so that the stage that grows under the policy shows. Each state is also timed once with the no-slip
iterations set to 0 (graph recaptured), so that the no-slip solve's share of the wall time is measured, not inferred
from kernel names. Then the states along the episodes are timed with the no-slip kernel launched in thread blocks of
other sizes (``--noslip-block-dims``; MuJoCo Warp's ``Model.block_dim.noslip_solve``, 32 by default, one thread per
world either way). Needs a CUDA device.

    python bench/profile_physics.py --tasks AdroitHandRelocate-v1 --worlds 400 --json out.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import torch

from bench_evaluation import physics_launch_ms, shipped_policies
from profile_training_step import kernel_table
from evaluation.tasks import get_task
from evaluation.warp_env import WarpBatchEnv

STAGES = (("noslip", "no-slip"), ("solve", "solver"), ("linesearch", "solver"), ("cholesky", "solver"),
          ("collision", "collision"), ("broadphase", "collision"), ("narrowphase", "collision"),
          ("convex", "collision"), ("primitive", "collision"), ("constraint", "constraint"), ("efc", "constraint"),
          ("limit", "constraint"), ("smooth", "smooth"), ("crb", "smooth"), ("factor", "smooth"), ("com", "smooth"),
          ("kinematics", "smooth"), ("rne", "smooth"), ("cacc", "smooth"), ("cfrc", "smooth"),
          ("actuator", "smooth"), ("passive", "smooth"), ("sensor", "sensor"), ("euler", "integrator"),
          ("implicit", "integrator"))


def stage_of(kernel: str) -> str:
    """The MuJoCo Warp stage a kernel's name points to (``other`` where none matches)."""
    words = [w for w in re.split(r"[^a-z0-9]+", kernel.lower()) if w]  # "kernel" must not match "rne"
    for marker, stage in STAGES:
        if any(word.startswith(marker) for word in words):
            return stage
    return "other"


def kernel_profile(env: WarpBatchEnv, calls: int) -> tuple[float, list[tuple[str, float, int]]]:
    """Profile ``calls`` physics launches; returns (kernel us per env step, every kernel as (name, us per env step,
    launches per env step), costliest first)."""
    with env.stream_scope():
        env.synchronize()
        _, kernel_us, rows = kernel_table(env._physics, calls)
    return kernel_us, rows


def saved_state(env: WarpBatchEnv) -> dict[str, torch.Tensor]:
    return {name: view.clone() for name, view in env._state_views.items()}


def restore(env: WarpBatchEnv, state: dict[str, torch.Tensor]) -> None:
    import mujoco_warp as mjw

    with env.stream_scope():
        for name, value in state.items():
            env._state_views[name].copy_(value)
        mjw.forward(env.m, env.d)
        env.synchronize()


@contextlib.contextmanager
def recaptured(env: WarpBatchEnv, settings: object, name: str, value: int,
               state: dict[str, torch.Tensor]) -> Iterator[None]:
    """Inside: ``settings.name = value`` (a MuJoCo Warp model option read when the physics is captured), the physics
    graph recaptured and the env at ``state``; on exit the option, the graph and ``state`` are put back."""
    original = getattr(settings, name)
    setattr(settings, name, value)
    try:
        env.recapture_physics()
        restore(env, state)
        yield
    finally:
        setattr(settings, name, original)
        env.recapture_physics()
        restore(env, state)


def measure(env: WarpBatchEnv, calls: int) -> dict:
    """Kernel profile and wall time at the env's current state, then the wall time without the no-slip solve, each
    from the same state."""
    state = saved_state(env)
    kernel_us, kernels = kernel_profile(env, calls)
    restore(env, state)
    with_noslip = physics_launch_ms(env, calls)
    with recaptured(env, env.m.opt, "noslip_iterations", 0, state):
        without_noslip = physics_launch_ms(env, calls)
    stages: dict[str, float] = defaultdict(float)
    for name, us, _ in kernels:
        stages[stage_of(name)] += us
    return {"kernel_us": kernel_us, "wall_ms": with_noslip, "wall_ms_without_noslip": without_noslip,
            "noslip_iterations": env.m.opt.noslip_iterations,
            "stages_us": dict(sorted(stages.items(), key=lambda kv: -kv[1])), "kernels": kernels[:25]}


def noslip_block_dims(env: WarpBatchEnv, dims: list[int], calls: int) -> list[dict]:
    """Wall ms per env step with the no-slip kernel launched in thread blocks of each size in ``dims`` (one thread
    per world either way, so the arithmetic is the same), each from the env's current state; and the largest qpos
    difference after the timed launches against the first size's. The env is left as it was."""
    state = saved_state(env)
    rows, reference = [], None
    for dim in dims:
        with recaptured(env, env.m.block_dim, "noslip_solve", dim, state):
            ms = physics_launch_ms(env, calls)
            qpos = env._state_views["qpos"].clone()
        reference = qpos if reference is None else reference
        rows.append({"block_dim": dim, "wall_ms": ms, "qpos_max_diff": float((qpos - reference).abs().max())})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["AdroitHandRelocate-v1"])
    parser.add_argument("--worlds", type=int, default=400)
    parser.add_argument("--steps", type=int, default=60, help="policy steps before the second profile")
    parser.add_argument("--policy", type=int, default=0, help="which of the task's shipped policies drives")
    parser.add_argument("--calls", type=int, default=10, help="physics launches per profile and per timing")
    parser.add_argument("--noslip-block-dims", type=int, nargs="*", default=[32, 8, 4, 2, 1],
                        help="thread-block sizes of the no-slip kernel to time along the episodes (first: baseline)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("profile_physics.py profiles CUDA kernels; it needs a CUDA device")
    results = []
    for name in args.tasks:
        task = get_task(name)
        policy = shipped_policies(task, "cuda")[args.policy]
        env = WarpBatchEnv(task, args.worlds, device="cuda:0", step_graph=False)
        obs = env.reset(seeds=0)
        at_rest = measure(env, args.calls)
        for _ in range(args.steps):
            obs = env.step(torch.as_tensor(policy.act(obs), device=env.device)).obs
        along = measure(env, args.calls)
        blocks = noslip_block_dims(env, args.noslip_block_dims, args.calls) if args.noslip_block_dims else []
        results.append({"task": task.env_id, "worlds": args.worlds, "policy_steps": args.steps,
                        "at_rest": at_rest, "under_policy": along, "noslip_block_dims": blocks})
        for label, r in (("at rest", at_rest), (f"after {args.steps} policy steps", along)):
            stages = ", ".join(f"{s} {us:.0f}" for s, us in r["stages_us"].items())
            print(f"\n{task.env_id}, {args.worlds} worlds, {label}: {r['wall_ms']:.2f} ms per env step "
                  f"({r['wall_ms_without_noslip']:.2f} without the no-slip solve), kernels {r['kernel_us']:.0f} us: "
                  f"{stages}")
            for kernel, us, n in r["kernels"][:12]:
                print(f"  {us:8.1f} us  x{n:<4} {kernel[:110]}")
        for row in blocks:
            print(f"  no-slip kernel in blocks of {row['block_dim']:>3} threads: {row['wall_ms']:.2f} ms per env step, "
                  f"qpos differs from the first by {row['qpos_max_diff']:.1e}")
        if args.json is not None:
            tmp = args.json.with_suffix(args.json.suffix + ".tmp")
            tmp.write_text(json.dumps({"device": torch.cuda.get_device_name(), "rows": results}, indent=2) + "\n")
            tmp.replace(args.json)


if __name__ == "__main__":
    main()
