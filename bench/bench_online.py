"""Online SAC throughput: env steps/s and gradient steps/s, Gymnasium (MuJoCo C, CPU) against MuJoCo Warp.

Three measurements per configuration, after a warm-up that compiles Warp kernels and captures graphs (reported
apart as ``init_s``):

* ``env``: the vector env alone with random actions through the trainer's env adapter (resets included);
* ``update``: SAC gradient steps alone on a filled replay buffer (eager, and replayed from a CUDA graph on CUDA);
* ``loop``: the real training loop (``OnlineTrainer``: collect, replay, updates), env steps/s and gradient
  steps/s together.

    python bench/bench_online.py --device cuda --env Hopper-v5 --num-envs 1024 4096 --gym-envs 16
    python bench/bench_online.py --device cpu --num-envs 4 --gym-envs 4 --iterations 30 --updates 1   # smoke

Prints one JSON object per measurement and a table at the end.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import torch

from yoeo_policies.online import OnlineTrainConfig, OnlineTrainer, ReplayBuffer, SACAgent, SACConfig
from yoeo_policies.online.envs import TorchVectorEnv, device_stream, make_vector_env
from yoeo_policies.online.sac import GraphedUpdates


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_env(env_id: str, backend: str, num_envs: int, device: torch.device, iterations: int) -> dict:
    start = time.perf_counter()
    env = TorchVectorEnv(make_vector_env(env_id, num_envs, backend, device), device)
    with device_stream(env.env):
        env.reset(seed=0)
        for _ in range(5):
            env.step(env.scale_actions(torch.rand(num_envs, env.act_dim, device=device) * 2 - 1))
        _sync(device)
        init_s = time.perf_counter() - start
        start = time.perf_counter()
        for _ in range(iterations):
            env.step(env.scale_actions(torch.rand(num_envs, env.act_dim, device=device) * 2 - 1))
        _sync(device)
        run_s = time.perf_counter() - start
    env.close()
    return {"what": "env", "backend": backend, "num_envs": num_envs, "init_s": round(init_s, 2),
            "ms_per_step": round(1e3 * run_s / iterations, 3), "env_steps_per_s": round(num_envs * iterations / run_s)}


def bench_update(obs_dim: int, act_dim: int, device: torch.device, sac: SACConfig, steps: int, capture: bool) -> dict:
    agent = SACAgent(obs_dim, act_dim, sac).to(device)
    agent.make_optimizers(capturable=capture)
    replay = ReplayBuffer(min(sac.buffer_size, 1_000_000), obs_dim, act_dim, device)
    n = replay.capacity
    replay.add(torch.randn(n, obs_dim, device=device), torch.rand(n, act_dim, device=device) * 2 - 1,
               torch.randn(n, device=device), torch.randn(n, obs_dim, device=device),
               (torch.rand(n, device=device) < 0.01).float())
    updater = GraphedUpdates(agent, lambda: replay.sample(sac.batch_size), capture)
    start = time.perf_counter()
    for i in range(8):
        updater(i % sac.actor_update_interval == 0)
    _sync(device)
    init_s = time.perf_counter() - start
    start = time.perf_counter()
    for i in range(steps):
        updater(i % sac.actor_update_interval == 0)
    _sync(device)
    run_s = time.perf_counter() - start
    return {"what": "update", "capture": capture, "batch_size": sac.batch_size, "init_s": round(init_s, 2),
            "ms_per_update": round(1e3 * run_s / steps, 3), "grad_steps_per_s": round(steps / run_s)}


def bench_loop(env_id: str, backend: str, num_envs: int, device: torch.device, sac: SACConfig,
               iterations: int) -> dict:
    warmup = 10
    config = OnlineTrainConfig(env_id=env_id, num_envs=num_envs, backend=backend,
                               total_env_steps=num_envs * warmup, sac=SACConfig.from_dict(
                                   {**sac.to_dict(), "learning_starts": 0}),
                               save_replay=False, archive_envs=0, checkpoint_interval_s=1e9,
                               snapshot_interval=10**12, log_interval=10**9)
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        trainer = OnlineTrainer(config, out, device=device, progress=False)
        trainer.start()
        trainer.train()  # compiles kernels, captures the update graphs
        _sync(device)
        init_s = time.perf_counter() - start
        steps0, grads0 = trainer.env_steps, trainer.grad_steps
        trainer.config.total_env_steps = num_envs * (warmup + iterations)
        start = time.perf_counter()
        trainer.train()
        _sync(device)
        run_s = time.perf_counter() - start
        trainer.close()
    return {"what": "loop", "backend": backend, "num_envs": num_envs, "batch_size": sac.batch_size,
            "updates_per_iteration": sac.updates_per_iteration, "capture": trainer.capture,
            "init_s": round(init_s, 2), "ms_per_iteration": round(1e3 * run_s / iterations, 3),
            "env_steps_per_s": round((trainer.env_steps - steps0) / run_s),
            "grad_steps_per_s": round((trainer.grad_steps - grads0) / run_s)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096], help="Warp worlds")
    parser.add_argument("--gym-envs", type=int, nargs="*", default=[16], help="Gymnasium sub-envs (CPU)")
    parser.add_argument("--iterations", type=int, default=200, help="timed vector steps / loop iterations")
    parser.add_argument("--update-steps", type=int, default=300, help="timed gradient steps")
    parser.add_argument("--batch-size", type=int, default=4096)
    parser.add_argument("--updates", type=int, default=16, help="gradient steps per iteration in the loop")
    parser.add_argument("--skip", nargs="*", default=[], choices=["env", "update", "loop"])
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    sac = SACConfig(batch_size=args.batch_size, updates_per_iteration=args.updates)
    results = []

    def report(row: dict) -> None:
        results.append(row)
        print(json.dumps(row), flush=True)

    configs = [("gymnasium", n, torch.device("cpu")) for n in args.gym_envs]
    configs += [("warp", n, device) for n in args.num_envs]
    if "env" not in args.skip:
        for backend, n, dev in configs:
            report(bench_env(args.env, backend, n, dev, args.iterations if backend == "warp" else
                             max(10, args.iterations // 4)))
    if "update" not in args.skip:
        probe = TorchVectorEnv(make_vector_env(args.env, 1, "gymnasium", "cpu"), "cpu")
        obs_dim, act_dim = probe.obs_dim, probe.act_dim
        probe.close()
        for capture in ([False, True] if device.type == "cuda" else [False]):
            report(bench_update(obs_dim, act_dim, device, sac, args.update_steps, capture))
    if "loop" not in args.skip:
        for backend, n, dev in configs:
            loop_sac = sac if backend == "warp" else SACConfig.from_dict(
                {**sac.to_dict(), "batch_size": min(256, args.batch_size), "updates_per_iteration": 1})
            report(bench_loop(args.env, backend, n, dev, loop_sac, args.iterations if backend == "warp" else
                              max(10, args.iterations // 4)))

    print(f"\n{args.env} on {device} ({torch.cuda.get_device_name(device) if device.type == 'cuda' else 'CPU'})")
    print(f"{'what':<7}{'backend':<11}{'envs':>6}{'batch':>7}{'upd/it':>7}{'graph':>7}{'ms':>10}"
          f"{'env steps/s':>14}{'grad steps/s':>14}{'init s':>8}")
    for r in results:
        ms = r.get("ms_per_step") or r.get("ms_per_update") or r.get("ms_per_iteration")
        print(f"{r['what']:<7}{r.get('backend', '-'):<11}{r.get('num_envs', '-'):>6}{r.get('batch_size', '-'):>7}"
              f"{r.get('updates_per_iteration', '-'):>7}{str(r.get('capture', '-')):>7}{ms:>10}"
              f"{r.get('env_steps_per_s', '-'):>14}{r.get('grad_steps_per_s', '-'):>14}{r['init_s']:>8}")


if __name__ == "__main__":
    main()
