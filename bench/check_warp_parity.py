"""Warp-vs-Gymnasium agreement on one device: a quick check to run wherever the warp backend runs.

    python bench/check_warp_parity.py --device cuda:0 --tasks Hopper-v5 HalfCheetah-v5 --steps 100
    python bench/check_warp_parity.py --device cpu --tasks Hopper-v5 --variants graph eager

For each task and variant (``graph``: physics replayed from a captured graph; ``eager``: plain
launches; ``nodet``: without MuJoCo Warp's deterministic contact/constraint ordering) it resets
``--worlds`` worlds with seeds 0.. and the matching Gymnasium envs, applies the same moderate random
actions to both (Gymnasium ``unwrapped.step``, so stepping goes on past termination) and prints the
largest observation and reward differences, termination mismatches and NaN/overflow flags.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.tasks import get_task  # noqa: E402
from evaluation.warp_env import WarpBatchEnv  # noqa: E402

def _flat(obs):
    return obs["observation"] if isinstance(obs, dict) else obs


VARIANTS = {"graph": {"graph": True}, "eager": {"graph": False}, "nodet": {"graph": True, "deterministic": False}}


def check(task_id: str, device: str, worlds: int, steps: int, variant: str) -> dict:
    task = get_task(task_id)
    env = WarpBatchEnv(task, worlds, device=device, **VARIANTS[variant])
    seeds = list(range(worlds))
    obs = env.reset(seeds=seeds).cpu().numpy()
    refs = [task.make_env() for _ in seeds]
    ref_obs = np.stack([_flat(ref.reset(seed=s)[0]) for ref, s in zip(refs, seeds)])
    row = {"task": task_id, "device": str(env.device), "variant": variant, "graph": env.uses_graph,
           "reset_err": float(np.abs(obs - ref_obs).max()), "first_bad_step": None}
    rng = np.random.default_rng(12345)
    obs_err, reward_err, term_mismatch, nonfinite, overflow = [], [], 0, 0, 0
    for step in range(steps):
        action = (0.3 * rng.uniform(-1, 1, (worlds, task.act_dim))).astype(np.float32)
        out = env.step(torch.from_numpy(action).to(env.device))
        results = [ref.unwrapped.step(action[i]) for i, ref in enumerate(refs)]
        ref_o = np.stack([_flat(r[0]) for r in results])
        err = float(np.abs(out.obs.cpu().numpy() - ref_o).max())
        obs_err.append(err)
        reward_err.append(float(np.abs(out.reward.cpu().numpy() - np.array([r[1] for r in results])).max()))
        term_mismatch += int((out.terminated.cpu().numpy() != np.array([r[2] for r in results])).sum())
        nonfinite += int(out.nonfinite.sum())
        overflow += int((out.overflow != 0).sum())
        if row["first_bad_step"] is None and (err > 1e-2 or not np.isfinite(err)):
            row["first_bad_step"] = step
    row.update(max_obs_err=max(obs_err), obs_err_at_10=obs_err[min(9, steps - 1)], max_reward_err=max(reward_err),
               termination_mismatches=term_mismatch, nonfinite=nonfinite, overflow=overflow)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--worlds", type=int, default=4)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--variants", nargs="+", default=["graph"], choices=sorted(VARIANTS))
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    rows = []
    for task_id in args.tasks:
        for variant in args.variants:
            rows.append(check(task_id, args.device, args.worlds, args.steps, variant))
            r = rows[-1]
            print(f"{r['task']:<22} {r['device']:<7} {r['variant']:<6} graph={r['graph']!s:<5} reset {r['reset_err']:.1e}"
                  f"  obs@10 {r['obs_err_at_10']:.1e}  max obs {r['max_obs_err']:.1e}  max reward {r['max_reward_err']:.1e}"
                  f"  term mismatches {r['termination_mismatches']}  nonfinite {r['nonfinite']}  overflow {r['overflow']}"
                  f"  first bad step {r['first_bad_step']}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
