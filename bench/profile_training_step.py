"""Where a YOEO training step's GPU time goes: kernels per step, kernel time per step, and the costliest kernels.

The wall time of a captured step is the sum of its kernels' run times plus the gaps between them. This script
profiles a few replayed steps (``yoeo_policies.steps.training_step``, CUDA graph, compiled losses, as training
runs them) with the torch profiler and prints, per stage and matmul precision, the kernel count and total kernel
time per step next to the wall time, then the kernels that cost most. Kernel time close to wall time means the step is compute-bound; far below it
means launch gaps dominate and fewer, larger kernels are the way down.

    python bench/profile_training_step.py --device cuda --tf32 off on --json prof.json
    python bench/profile_training_step.py --tf32 on --autotune table --weight-grad-splits 1 3 --stage2-gathers eager compiled
    python bench/profile_training_step.py --tf32 on --autotune table --matmul-shapes   # which matmuls run as ATen
    python bench/profile_training_step.py --tf32 on --autotune table \
        --inductor-options default test_configs.force_filter_reduction_configs=True triton.persistent_reductions=False
    python bench/profile_training_step.py --tf32 on --autotune table --soft-bound logsumexp pointwise

Inductor picks the launch configuration of each small reduction by timing its candidates when it first runs, so
the same step can differ between processes (the "reductions" column: Triton reduction kernels' time per step);
``bench/profile_processes.py`` runs this script in several fresh processes and compares them.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import functools
import json
import time
from collections import defaultdict
from collections.abc import Iterator

import torch
from torch.profiler import ProfilerActivity, profile

from bench_training import random_dataset, timed
from yoeo_policies import algorithm
from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.capture import CapturedStep
from yoeo_policies.config import YOEOConfig, check_inductor_options
from yoeo_policies.data.nstep import NStepSampler
from yoeo_policies.steps import training_step
from yoeo_policies.trainer import cuda_matmul_tf32


@contextlib.contextmanager
def preferred_blas(name: str) -> Iterator[None]:
    """torch's preferred BLAS library set to ``name`` while inside ("default" leaves it as it is)."""
    previous = torch.backends.cuda.preferred_blas_library()
    if name != "default":
        torch.backends.cuda.preferred_blas_library(name)
    try:
        yield
    finally:
        torch.backends.cuda.preferred_blas_library(previous)


def parse_inductor_options(text: str) -> dict[str, object]:
    """``"default"`` -> ``{}``; ``"a.b=True,c=3"`` -> ``{"a.b": True, "c": 3}`` (values as Python literals, else
    strings), checked against Inductor's config names and types."""
    if text == "default":
        return {}
    options: dict[str, object] = {}
    for item in text.split(","):
        name, sep, raw = item.partition("=")
        if not sep or not name.strip():
            raise argparse.ArgumentTypeError(f"inductor options are NAME=VALUE[,NAME=VALUE] or 'default', got {item!r}")
        try:
            value: object = ast.literal_eval(raw.strip())
        except (ValueError, SyntaxError):
            value = raw.strip()
        options[name.strip()] = value
    try:
        return check_inductor_options(options)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def options_label(options: dict[str, object]) -> str:
    """The row label of a set of Inductor options."""
    return ",".join(f"{name}={value}" for name, value in options.items()) or "default"


def pointwise_soft_upper_bound(bound: torch.Tensor, q_values: torch.Tensor, temperature: float) -> torch.Tensor:
    """``algorithm.soft_upper_bound`` (Eq. 3's ``T log[exp(Y/T) + sum_k exp(Q_k/T)]``) as element-wise ops over
    the K + 1 columns instead of a ``logsumexp`` reduction, so that Inductor fuses it into pointwise kernels and
    has no reduction configuration to pick. The shift is the columns' maximum, detached: it cancels exactly, so
    the gradient is the same softmax."""
    columns = [bound, *q_values.unbind(-1)]
    shift = functools.reduce(torch.maximum, columns).detach()
    total = functools.reduce(torch.add, [torch.exp((column - shift) / temperature) for column in columns])
    return shift + temperature * torch.log(total)


SOFT_BOUNDS = {"logsumexp": algorithm.soft_upper_bound, "pointwise": pointwise_soft_upper_bound}


@contextlib.contextmanager
def soft_bound(kind: str) -> Iterator[None]:
    """The stage-2 loss computes its soft upper bound with ``SOFT_BOUNDS[kind]`` while inside (it is compiled
    at the first step, so the whole row runs inside)."""
    original = algorithm.soft_upper_bound
    algorithm.soft_upper_bound = SOFT_BOUNDS[kind]
    try:
        yield
    finally:
        algorithm.soft_upper_bound = original


REDUCTION_KERNEL_PREFIXES = ("triton_per_", "triton_red_")


def reduction_us(by_name: list[tuple[str, float, int]]) -> float:
    """Device us per step of the Triton reduction kernels (persistent ``triton_per_*`` and looped
    ``triton_red_*``) among ``kernel_table``'s kernels."""
    return sum(us for name, us, _ in by_name if name.startswith(REDUCTION_KERNEL_PREFIXES))


def profile_variants(args: argparse.Namespace) -> list[tuple[str, str, str, object, int, dict[str, object], str]]:
    """Every profiled learner: (TF32, autotune, BLAS, weight-grad splits, split max fan-in (0: every layer),
    Inductor options, soft bound), the cross product of the arguments' values (a fan-in only with splits > 1)."""
    return [(p, a, b, k, f, o, sb) for a in args.autotune for p in args.tf32 for b in args.blas
            for k in args.weight_grad_splits for f in (args.split_max_fan_in if k != 1 else [0])
            for o in args.inductor_options for sb in args.soft_bound]


def kernel_table(step, steps: int) -> tuple[int, float, list[tuple[str, float, int]]]:
    """Profile ``steps`` calls of ``step``; returns (kernels per step, kernel us per step, every kernel as
    (name, us per step, launches per step), costliest first)."""
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(steps):
            step()
        torch.cuda.synchronize()
    per_name: dict[str, list[float]] = defaultdict(list)
    for event in prof.events():
        if event.device_type == torch.autograd.DeviceType.CUDA and event.device_time > 0:
            per_name[event.name].append(event.device_time)
    count = sum(len(v) for v in per_name.values())
    total = sum(sum(v) for v in per_name.values())
    by_name = sorted(((name, sum(v) / steps, len(v) // steps) for name, v in per_name.items()),
                 key=lambda row: -row[1])
    return count // steps, total / steps, by_name


MATMUL_OPS = ("aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm", "aten::matmul")


def matmul_shapes(step_fn, steps: int = 3) -> list[tuple[str, str, float, int]]:
    """The eager ATen matmuls (Inductor's extern kernels, outside the gemm table) of ``steps`` uncaptured calls of
    ``step_fn``: (op, input shapes, device us per step, calls per step), costliest first. Inductor's own Triton
    matmuls are not ATen ops and do not appear."""
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA], record_shapes=True) as prof:
        for _ in range(steps):
            step_fn()
        torch.cuda.synchronize()
    rows = [(e.key, str(e.input_shapes), e.device_time_total / steps, e.count // steps)
            for e in prof.key_averages(group_by_input_shape=True) if e.key in MATMUL_OPS]
    return sorted(rows, key=lambda row: -row[2])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--obs-dim", type=int, default=11)
    parser.add_argument("--act-dim", type=int, default=3)
    parser.add_argument("--tf32", nargs="+", default=["off", "on"], choices=["off", "on"])
    parser.add_argument("--no-compile", action="store_true", help="profile the uncompiled losses")
    parser.add_argument("--autotune", nargs="+", default=["off"], choices=["off", "table", "gemm", "full"],
                        help="compile the losses without Inductor's autotuning, with the gemm table's matmul "
                             "kernels (table), with its matmul autotuning (Triton templates with fused epilogues), "
                             "and/or with every kernel tuned (max_autotune)")
    parser.add_argument("--blas", nargs="+", default=["default"], choices=["default", "cublas", "cublaslt"],
                        help="torch's preferred BLAS library for the matmuls (torch.backends.cuda.preferred_blas_library)")
    parser.add_argument("--weight-grad-splits", type=lambda v: v if v == "auto" else int(v), nargs="+",
                        default=["auto"], help="YOEOConfig.weight_grad_splits values to profile (row blocks of the "
                                                "weight gradients; default auto, what training uses: 3 on CUDA with compiled losses)")
    parser.add_argument("--split-max-fan-in", type=int, nargs="+", default=[0],
                        help="YOEOConfig.weight_grad_split_max_fan_in values (0: every layer): with splits > 1, only "
                             "layers with at most this many inputs split their weight gradients")
    parser.add_argument("--stage2-gathers", nargs="+", default=["compiled"], choices=["eager", "compiled"],
                        help="stage 2's batch and Y-levels gathers eager or compiled (ActionValueStep's "
                             "compile_gathers; the trainer compiles them with the losses on CUDA)")
    parser.add_argument("--inductor-options", type=parse_inductor_options, nargs="+", default=[{}],
                        metavar="NAME=VALUE[,NAME=VALUE]",
                        help="sets of further Inductor config values for the compiled losses, one row each "
                             "(YOEOLearner.compile_losses' inductor_options; 'default': none)")
    parser.add_argument("--soft-bound", nargs="+", default=["logsumexp"], choices=sorted(SOFT_BOUNDS),
                        help="the regulariser's log-sum-exp as torch.logsumexp (the library's) and/or as "
                             "element-wise ops over its columns (no reduction kernel)")
    parser.add_argument("--steps", type=int, default=20, help="profiled steps per row")
    parser.add_argument("--timed-steps", type=int, default=1000, help="steps timed for each row's wall time")
    parser.add_argument("--matmul-shapes", action="store_true",
                        help="also list each row's eager ATen matmuls with their input shapes (uncaptured steps)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type != "cuda":
        raise SystemExit("profile_training_step.py profiles CUDA kernels; pass a CUDA device")
    torch.manual_seed(0)
    sampler = NStepSampler(random_dataset(args.obs_dim, args.act_dim, 200_000), device=device)
    rows = []
    for precision, autotune, blas, splits, fan_in, inductor_options, bound_kind in profile_variants(args):
        with cuda_matmul_tf32(precision == "on"), preferred_blas(blas), soft_bound(bound_kind):
            config = YOEOConfig(weight_grad_splits=splits, weight_grad_split_max_fan_in=fan_in or None)
            learner = YOEOLearner(args.obs_dim, args.act_dim, config).to(device)
            learner.make_optimizers(capturable=True)
            if not args.no_compile:
                learner.compile_losses(autotune=autotune, inductor_options=inductor_options)
            stages = [("stage1", "stage 1", None)] + [("stage2", "stage 2", g) for g in args.stage2_gathers]
            for stage_name, stage, gathers in stages:
                began = time.perf_counter()
                compile_gathers = gathers == "compiled"
                step_fn = training_step(learner, sampler, 100, stage_name, compile_gathers)
                step = CapturedStep(step_fn, capture=True)
                step()
                torch.cuda.synchronize()
                compile_s = time.perf_counter() - began
                wall_ms = timed(step, args.timed_steps, device)
                kernels, kernel_us, by_name = kernel_table(step, args.steps)
                shapes = matmul_shapes(step_fn) if args.matmul_shapes else []
                rows.append({"tf32": precision, "autotune": autotune, "blas": blas, "splits": splits if not fan_in else f"{splits} (fan-in <= {fan_in})", "stage": stage, "gathers": gathers or "-", "wall_ms": wall_ms, "kernels": kernels,
                             "kernel_us": kernel_us, "reduction_us": reduction_us(by_name),
                             "inductor_options": options_label(inductor_options), "soft_bound": bound_kind, "compile_s": compile_s, "gemm_table": learner.gemm_table,
                             "kernels_by_name": by_name, "aten_matmuls": shapes})
                print(f"{stage} (gathers {gathers or '-'}), TF32 {precision}, autotune {autotune}, Inductor "
                      f"{options_label(inductor_options)}, soft bound {bound_kind}: {wall_ms:.3f} ms/step, {kernels} kernels, "
                      f"compiled and captured in {compile_s:.0f} s, gemm table {learner.gemm_table}", flush=True)
                if args.json:  # after every row, so that a run cut short keeps what it measured
                    with open(args.json, "w") as handle:
                        json.dump({"device": torch.cuda.get_device_name(device), "rows": rows}, handle, indent=2)
    print(f"\nYOEO step profile, {torch.cuda.get_device_name(device)}, torch {torch.__version__}, "
          f"compiled losses: {not args.no_compile}, CUDA graph\n")
    print("| stage | gathers | TF32 | autotuned | BLAS | weight-grad splits | Inductor options | soft bound | wall ms/step | "
          "kernels/step | kernel time us/step | reductions us/step | gaps us/step |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['stage']} | {r['gathers']} | {r['tf32']} | {r['autotune']} | {r['blas']} | {r['splits']} | "
              f"{r['inductor_options']} | {r['soft_bound']} | {r['wall_ms']:.3f} | {r['kernels']} | {r['kernel_us']:.0f} | "
              f"{r['reduction_us']:.1f} | {r['wall_ms'] * 1e3 - r['kernel_us']:.0f} |")
    for r in rows:
        print(f"\n{r['stage']} (gathers {r['gathers']}), TF32 {r['tf32']}, autotuned {r['autotune']}, BLAS {r['blas']}, splits {r['splits']}, Inductor {r['inductor_options']}, soft bound {r['soft_bound']}: costliest kernels (us per step, launches per step)")
        for name, us, n in r["kernels_by_name"][:10]:
            print(f"  {us:7.1f}  x{n:<3} {name[:110]}")
        if r["aten_matmuls"]:
            print("  eager ATen matmuls, uncaptured (us per step, calls per step, input shapes):")
            for op, shapes, us, n in r["aten_matmuls"]:
                print(f"  {us:7.1f}  x{n:<3} {op} {shapes}")


if __name__ == "__main__":
    main()
