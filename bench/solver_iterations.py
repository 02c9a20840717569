"""Why a batched Adroit step costs more under a policy than at rest: the constraint solver's work per world.

MuJoCo Warp steps every world of a batch together, and its solver loops (Newton iterations, and the line search
inside each) run until the slowest world has converged. A batched step therefore costs about the *largest* amount of
solver work of any world, where MuJoCo C, one world per process, pays each world's own. This runs a task's shipped
policies on MuJoCo C (the Gymnasium env, one substep at a time) and records, for every physics substep, the solver
iterations (``solver_niter``, the largest over constraint islands: the Newton iterations plus the no-slip sweeps,
which MuJoCo C adds to the same count; the Adroit models allow 20 of each), the Newton line-search evaluations
(``solver[i].neval``, summed) and constraint rows (``nefc``) of each episode; then compares, per substep and averaged over the
episode, the mean over episodes with the maximum over them. The same from the reset state with zero controls is the "at rest" row.

    python bench/solver_iterations.py --tasks AdroitHandHammer-v1 AdroitHandDoor-v1 --episodes 20 --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np

from bench_evaluation import shipped_policies
from evaluation.tasks import get_task

ADROIT = ["AdroitHandPen-v1", "AdroitHandDoor-v1", "AdroitHandHammer-v1", "AdroitHandRelocate-v1"]


def solver_work(data: mujoco.MjData) -> tuple[float, float]:
    """The last step's solver iterations (Newton plus no-slip) and Newton line-search evaluations of one world.

    MuJoCo C solves each constraint island on its own and keeps statistics per island; MuJoCo Warp solves a world
    as one system, iterating until its slowest part has converged. So this gives the largest island's iteration
    count and the line-search evaluations summed over the islands.
    """
    islands = max(int(data.nisland), 1)
    niter = [int(data.solver_niter[i]) for i in range(islands)]
    evals = sum(data.solver[i * mujoco.mjNSOLVER + j].neval
                for i in range(islands) for j in range(min(niter[i], mujoco.mjNSOLVER)))
    return float(max(niter)), float(evals)


def substep_records(env: gym.Env, policy, seed: int, steps: int) -> np.ndarray:
    """``(steps * frame_skip, 3)`` solver iterations, line-search evaluations and constraint rows of every substep
    of one episode (``policy`` None: zero controls); rows after an episode that ends early are NaN (a finished
    world is frozen in the batch and costs the solver nothing)."""
    unwrapped = env.unwrapped
    model, data = unwrapped.model, unwrapped.data
    rows: list[tuple[float, float, float]] = []

    def step_recorded(ctrl, n_frames):  # mj_step(nstep=n) is n single steps; record each
        data.ctrl[:] = ctrl
        for _ in range(n_frames):
            mujoco.mj_step(model, data)
            rows.append((*solver_work(data), float(data.nefc)))
        mujoco.mj_rnePostConstraint(model, data)

    unwrapped._step_mujoco_simulation = step_recorded
    obs, _ = env.reset(seed=seed)
    zero = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(zero if policy is None else policy(obs))
        if terminated or truncated:
            break
    out = np.full((steps * unwrapped.frame_skip, 3), np.nan)
    out[:len(rows)] = rows
    return out


def summarise(records: np.ndarray) -> dict[str, float]:
    """Mean over episodes against max over episodes, per substep, averaged over the substeps (records: episodes x
    substeps x 3)."""
    mean = np.nanmean(records, axis=0)
    peak = np.nanmax(records, axis=0)
    return {"iterations_mean": float(np.nanmean(mean[:, 0])), "iterations_max": float(np.nanmean(peak[:, 0])),
            "ls_evals_mean": float(np.nanmean(mean[:, 1])), "ls_evals_max": float(np.nanmean(peak[:, 1])),
            "nefc_mean": float(np.nanmean(mean[:, 2])), "nefc_max": float(np.nanmean(peak[:, 2]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=ADROIT)
    parser.add_argument("--episodes", type=int, default=20, help="episodes per policy (seeds 0, 1, ...)")
    parser.add_argument("--steps", type=int, default=None, help="env steps per episode (default: the task's limit)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    rows = []
    for name in args.tasks:
        task = get_task(name)
        steps = args.steps or task.max_episode_steps
        env = gym.make(task.env_id)
        opt = env.unwrapped.model.opt
        policies = [("at rest", None)] + [(f"shipped {j}", p) for j, p in enumerate(shipped_policies(task, "cpu"))]
        for label, policy in policies:
            records = np.stack([substep_records(env, policy, seed, steps) for seed in range(args.episodes)])
            row = {"task": task.env_id, "policy": label, "episodes": args.episodes, "steps": steps,
                   "iterations_limit": int(opt.iterations), "ls_iterations_limit": int(opt.ls_iterations),
                   **summarise(records)}
            rows.append(row)
            print(f"{task.env_id} {label}: done", flush=True)
        env.close()
    header = ("| task | policy | episodes | Newton + no-slip iterations per substep: mean / max over episodes "
              "(limit of each) | "
              "line-search evaluations: mean / max | constraint rows: mean / max |")
    print("\n" + header + "\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['policy']} | {r['episodes']} | {r['iterations_mean']:.1f} / "
              f"{r['iterations_max']:.1f} ({r['iterations_limit']}) | {r['ls_evals_mean']:.1f} / "
              f"{r['ls_evals_max']:.1f} | {r['nefc_mean']:.0f} / {r['nefc_max']:.0f} |")
    if args.json is not None:
        tmp = args.json.with_suffix(args.json.suffix + ".tmp")
        tmp.write_text(json.dumps({"rows": [{k: (None if isinstance(v, float) and math.isnan(v) else v)
                                              for k, v in r.items()} for r in rows]}, indent=2) + "\n")
        tmp.replace(args.json)


if __name__ == "__main__":
    main()
