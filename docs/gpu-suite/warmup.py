"""Compile MuJoCo Warp kernels of the evaluation tasks (cache in ~/.cache/warp) with zero-action policies."""
import time, torch
from evaluation import evaluate

ACTION_DIMS = {"Hopper-v5": 3, "HalfCheetah-v5": 6, "Walker2d-v5": 6, "AdroitHandDoor-v1": 28, "FrankaKitchen-v1": 9}
for task, dim in ACTION_DIMS.items():
    def zero(obs, dim=dim):
        first = next(iter(obs.values())) if isinstance(obs, dict) else obs
        return torch.zeros(first.shape[0], dim, device=first.device) if torch.is_tensor(first) else \
            __import__("numpy").zeros((first.shape[0], dim), "float32")
    t0 = time.time()
    try:
        r = evaluate(zero, task, episodes=100, backend="warp", device="cuda", max_episode_steps=5, progress=False)
        print(task, f"{time.time() - t0:.1f}s", r.summary if hasattr(r, "summary") else "", flush=True)
    except Exception as e:  # keep warming the others
        print(task, "FAILED", type(e).__name__, e, flush=True)
