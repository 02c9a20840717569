"""Stage-1 and stage-2 training step time: yoeo-policies vs a straightforward implementation.

The straightforward implementation is what one writes first: one ``nn.Module`` per ensemble member and a Python
loop over members, eager PyTorch. Ours evaluates each ensemble as batched tensors and, on CUDA, replays the whole
step (sampling, forward, backward, optimiser, EMA) from a captured CUDA graph. Our rows time the steps training
runs (``yoeo_policies.steps.training_step``): stage 2 reads the frozen Y's levels from a table built before timing.

    python bench/bench_training.py --device cuda --steps 2000
    python bench/bench_training.py --device cpu --steps 50          # a quick look on a laptop

Prints a table of milliseconds per step and the hours 1M steps would take.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import torch
from torch import nn

from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.capture import CapturedStep
from yoeo_policies.config import YOEOConfig
from yoeo_policies.data.episodes import EpisodeDataset
from yoeo_policies.data.nstep import NStepSampler
from yoeo_policies.gemm_recording import shape_dataset
from yoeo_policies.steps import training_step
from yoeo_policies.trainer import cuda_matmul_tf32


def random_dataset(obs_dim: int, act_dim: int, transitions: int, seed: int = 0) -> EpisodeDataset:
    """Random data of the given sizes (only the shapes matter for timing)."""
    return shape_dataset(obs_dim, act_dim, transitions, seed)


# ---------------------------------------------------------------- the straightforward baseline
def mlp(sizes, act):
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), act()]
    return nn.Sequential(*layers[:-1])


class NaiveIQN(nn.Module):
    def __init__(self, obs_dim):
        super().__init__()
        self.psi = mlp([obs_dim, 256, 256, 64], nn.ReLU)
        self.phi = nn.Linear(64, 64)
        self.f = mlp([64, 256, 256, 1], nn.ReLU)
        self.register_buffer("freq", math.pi * torch.arange(64.0))

    def forward(self, obs, taus):
        feat = self.psi(obs).unsqueeze(1)
        emb = torch.relu(self.phi(torch.cos(taus.unsqueeze(-1) * self.freq)))
        return self.f(feat * emb).squeeze(-1)


class Naive:
    """One module per member, Python loops, eager; same math as ours."""

    def __init__(self, obs_dim, act_dim, device, members=5):
        self.ys = [NaiveIQN(obs_dim).to(device) for _ in range(members)]
        self.yt = [NaiveIQN(obs_dim).to(device) for _ in range(members)]
        for y, t in zip(self.ys, self.yt):
            t.load_state_dict(y.state_dict())
        self.qs = [mlp([obs_dim + act_dim, 256, 256, 1], nn.SiLU).to(device) for _ in range(members)]
        self.actor = mlp([obs_dim, 256, 256, act_dim], nn.SiLU).to(device)
        self.yopt = [torch.optim.Adam(y.parameters(), 1e-4) for y in self.ys]
        self.qopt = [torch.optim.AdamW(q.parameters(), 1e-3, weight_decay=1e-5) for q in self.qs]
        self.aopt = torch.optim.Adam(self.actor.parameters(), 3e-4)
        self.act_dim = act_dim

    def stage1(self, batch):
        for e, (y, t, opt) in enumerate(zip(self.ys, self.yt, self.yopt)):
            taus = torch.rand(batch.returns.shape[1], 16, device=batch.returns.device)
            pred = y(batch.observations[e], taus)
            with torch.no_grad():
                target = batch.returns[e, :, None] + batch.discounts[e, :, None] * t(
                    batch.next_observations[e], torch.rand_like(taus))
            delta = target.unsqueeze(1) - pred.unsqueeze(2)
            huber = torch.where(delta.abs() <= 1, 0.5 * delta**2, delta.abs() - 0.5)
            loss = ((taus.unsqueeze(2) - (delta.detach() <= 0).float()).abs() * huber).mean(2).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            with torch.no_grad():
                for pt, p in zip(t.parameters(), y.parameters()):
                    pt.lerp_(p, 0.005)

    def stage2(self, batch):
        for e, (q, y, opt) in enumerate(zip(self.qs, self.ys, self.qopt)):
            s, a = batch.observations[e], batch.actions[e]
            with torch.no_grad():
                tau = lambda v: torch.full((s.shape[0], 1), v, device=s.device)  # noqa: E731
                target = batch.returns[e] + batch.discounts[e] * y(batch.next_observations[e], tau(0.5)).squeeze(-1)
                hi, lo = y(s, tau(0.9)).squeeze(-1), y(s, tau(0.1)).squeeze(-1)
                pa = self.actor(s).tanh().unsqueeze(1)
                prop = (pa + (torch.randn(s.shape[0], 10, self.act_dim, device=s.device) * 0.3).clamp(-0.5, 0.5)).clamp(-1, 1)
                uni = torch.rand(s.shape[0], 10, self.act_dim, device=s.device) * 2 - 1
            srep = s.unsqueeze(1).expand(-1, 10, -1)
            qd = q(torch.cat([s, a], -1)).squeeze(-1)
            qp = q(torch.cat([srep, prop], -1)).squeeze(-1)
            qu = q(torch.cat([srep, uni], -1)).squeeze(-1)
            reg = torch.logsumexp(torch.cat([hi[:, None], qp], 1), 1) + torch.logsumexp(torch.cat([lo[:, None], qu], 1), 1)
            loss = (0.5 * (qd - target) ** 2 + 0.1 * reg).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        s = batch.observations[0]
        pa = self.actor(s).tanh()
        qmin = torch.stack([q(torch.cat([s, pa], -1)).squeeze(-1) for q in self.qs]).min(0).values
        self.aopt.zero_grad()
        (-qmin.mean()).backward()
        self.aopt.step()


def timed(fn, steps, device):
    for _ in range(5):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(steps):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - start) / steps * 1e3


# variant name -> (compile the losses, replay the step from a CUDA graph)
VARIANTS = {"eager": (False, False), "graph": (False, True), "compile": (True, False), "compile+graph": (True, True)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--steps", type=int, default=None, help="timed steps per row")
    parser.add_argument("--obs-dim", type=int, default=11)
    parser.add_argument("--act-dim", type=int, default=3)
    parser.add_argument("--transitions", type=int, default=200_000)
    parser.add_argument("--skip-naive", action="store_true")
    parser.add_argument("--variants", nargs="+", default=None, choices=sorted(VARIANTS),
                        help="our step variants (default: eager, graph, compile+graph on CUDA; eager on the CPU)")
    parser.add_argument("--tf32", nargs="+", default=None, choices=["off", "on"],
                        help="CUDA matmuls of our variants in full float32 and/or TF32 (default: both on CUDA; the "
                             "straightforward baseline always runs in float32)")
    parser.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = parser.parse_args()
    device = torch.device(args.device)
    steps = args.steps or (2000 if device.type == "cuda" else 50)
    torch.manual_seed(0)
    sampler = NStepSampler(random_dataset(args.obs_dim, args.act_dim, args.transitions), device=device)
    rows = []

    def add(impl, stage, ms):
        rows.append({"implementation": impl, "stage": stage, "ms_per_step": ms, "hours_per_1M": ms * 1e3 / 3600})
        print(f"  {impl}, {stage}: {ms:.3f} ms/step", flush=True)

    if not args.skip_naive:
        naive = Naive(args.obs_dim, args.act_dim, device)
        add("straightforward (module per member, loop)", "stage 1", timed(lambda: naive.stage1(sampler.sample(100, 5)), steps, device))
        add("straightforward (module per member, loop)", "stage 2", timed(lambda: naive.stage2(sampler.sample(100, 5)), steps, device))

    variants = args.variants or (["eager", "graph", "compile+graph"] if device.type == "cuda" else ["eager"])
    precisions = args.tf32 or (["off", "on"] if device.type == "cuda" else ["off"])
    for variant in variants:
        for precision in precisions:
            compiled, capture = VARIANTS[variant]
            with cuda_matmul_tf32(precision == "on"):
                learner = YOEOLearner(args.obs_dim, args.act_dim, YOEOConfig()).to(device)
                learner.make_optimizers(capturable=capture)
                if compiled:  # as the trainer compiles: the config's gemm table, stage 2's gathers on CUDA
                    learner.compile_losses(autotune=learner.config.compile_autotune)
                gathers = compiled and device.type == "cuda"
                name = "yoeo-policies batched" + (" + compiled losses" if compiled else "") + (
                    f" ({learner.gemm_table})" if compiled and learner.gemm_table else "") + (
                    " + CUDA graph" if capture else " (eager)") + (" + TF32" if precision == "on" else "")
                for stage, label in (("stage1", "stage 1"), ("stage2", "stage 2")):
                    step = CapturedStep(training_step(learner, sampler, 100, stage, gathers), capture=capture)
                    add(name, label, timed(step, steps, device))

    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU x{torch.get_num_threads()} threads"
    print(f"\nYOEO training step, obs {args.obs_dim}, act {args.act_dim}, batch 100 x 5 members, device: {gpu}, "
          f"torch {torch.__version__}, {steps} timed steps\n")
    print(f"| {'implementation':<60} | {'stage':<7} | {'ms/step':>8} | {'h per 1M':>8} |")
    print(f"|{'-' * 62}|{'-' * 9}|{'-' * 10}|{'-' * 10}|")
    for r in rows:
        print(f"| {r['implementation']:<60} | {r['stage']:<7} | {r['ms_per_step']:8.3f} | {r['hours_per_1M']:8.2f} |")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"device": gpu, "rows": rows}, handle, indent=2)


if __name__ == "__main__":
    main()
