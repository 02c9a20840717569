"""Record the gemm table of this GPU: the matmul kernels Inductor's autotuning picks for the YOEO training step.

Compiles both stages' losses with matmul autotuning (``compile_autotune="gemm"``) at the paper's network sizes
with Inductor's caches off, records the winning kernel of every matmul (:mod:`yoeo_policies.gemm_table`) and
writes the table that ``compile_autotune="table"`` (the default) then compiles with, without benchmarking.
Takes several minutes (6-8 on an H100 or H200). The table is saved after every matmul recorded (``"complete":
false`` until the end); run again with the same ``--out`` to continue a recording cut short: matmuls already in it
are not autotuned again. Prints a table of the recorded matmuls.

    python bench/record_gemm_table.py --out yoeo_policies/gemm_tables/sm90.json
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

import torch

from bench_training import random_dataset
from yoeo_policies import gemm_table
from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.capture import CapturedStep
from yoeo_policies.config import YOEOConfig
from yoeo_policies.data.nstep import NStepSampler
from yoeo_policies.steps import training_step
from yoeo_policies.trainer import cuda_matmul_tf32


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--obs-dim", type=int, default=11, help="observation size (Hopper: 11)")
    parser.add_argument("--act-dim", type=int, default=3, help="action size (Hopper: 3)")
    parser.add_argument("--out", default=None, help="table path (default: the shipped table of this GPU)")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type != "cuda":
        raise SystemExit("record_gemm_table.py records CUDA kernels; pass a CUDA device")
    out = args.out or str(gemm_table.TABLE_DIR / f"{gemm_table.capability_name(device)}.json")
    torch.manual_seed(0)
    config = YOEOConfig()
    sampler = NStepSampler(random_dataset(args.obs_dim, args.act_dim, 20_000), device=device)
    timings: dict[str, float] = {}

    def compile_and_run() -> None:
        with cuda_matmul_tf32(config.tf32):
            learner = YOEOLearner(args.obs_dim, args.act_dim, config).to(device)
            learner.make_optimizers(capturable=True)
            learner.compile_losses(autotune="gemm")
            for stage in ("stage1", "stage2"):
                began = time.perf_counter()
                CapturedStep(training_step(learner, sampler, config.batch_size, stage), capture=True)()
                torch.cuda.synchronize()
                timings[stage] = time.perf_counter() - began
                print(f"{stage}: compiled, autotuned and captured in {timings[stage]:.0f} s", flush=True)

    recorded_for = {"obs_dim": args.obs_dim, "act_dim": args.act_dim, "batch_size": config.batch_size,
                    "config": "YOEOConfig()", "tf32": config.tf32}
    entries = gemm_table.read_table(out)["entries"] if Path(out).is_file() else {}
    print(f"continuing {out}: {len(entries)} matmuls recorded before" if entries else f"recording {out}", flush=True)

    def save_partial(recorded: dict) -> None:
        gemm_table.write_table(gemm_table.make_table_document(dict(sorted(recorded.items())), device,
                                                              recorded_for=recorded_for, complete=False), out)

    document = gemm_table.record_table(compile_and_run, device, entries, save_partial, recorded_for=recorded_for,
                                       complete=True)
    document["recording_s"] = {stage: round(seconds, 1) for stage, seconds in timings.items()}
    gemm_table.write_table(document, out)
    kinds = Counter(configs[0]["template_id"] for configs in document["entries"].values())
    print(f"\ngemm table for {document['device_name']} ({document['capability']}), torch {document['torch']}: "
          f"{len(document['entries'])} matmuls -> {out}\n")
    print("| kernel | matmuls |")
    print("|---|---|")
    for kind, count in kinds.most_common():
        print(f"| {kind} | {count} |")


if __name__ == "__main__":
    main()
