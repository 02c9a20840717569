"""Compile the MuJoCo Warp kernels of evaluation tasks (cache in ~/.cache/warp): 100 worlds, 5 zero-action steps.

    python docs/gpu-suite/warmup.py [TASK ...]      # default: all eight tasks, one after another

Run one process per task (``bench_call.sh`` does) to compile them in parallel: cold, Hopper takes about 61 s,
Door 168 s and Kitchen 228 s on an H100 host.
"""
import sys
import time

import numpy as np
import torch

from evaluation import evaluate
from evaluation.tasks import get_task, known_tasks


def zero_policy(act_dim: int):
    def act(obs):
        first = obs
        while isinstance(first, dict):
            first = next(iter(first.values()))
        if torch.is_tensor(first):
            return torch.zeros(first.shape[0], act_dim, device=first.device)
        return np.zeros((first.shape[0], act_dim), np.float32)
    return act


for name in sys.argv[1:] or known_tasks():
    task = get_task(name)
    start = time.time()
    try:
        evaluate(zero_policy(task.act_dim), task, episodes=100, backend="warp", device="cuda", max_episode_steps=5,
                 progress=False)
        print(task.env_id, f"compiled in {time.time() - start:.1f} s", flush=True)
    except Exception as exc:  # keep warming the others
        print(task.env_id, "FAILED", type(exc).__name__, exc, flush=True)
