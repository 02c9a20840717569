"""Check that stopped and resumed YOEO and BC runs end where uninterrupted ones do, on any device.

On the CPU the parameters must be bit-for-bit equal (tests/test_train_resume.py checks that); on CUDA a resumed
run loads its state and captures the step graph again, and this script reports how close it ends (max abs
difference of every parameter) and whether the metric rows are logged at the same steps.

    python bench/check_train_resume.py --device cuda [--steps 200] [--compile]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from yoeo_policies import BCConfig, YOEOConfig, train, train_bc
from yoeo_policies.data import contextual_bandit_dataset


def yoeo_config(steps: int, compile_losses: bool) -> YOEOConfig:
    config = YOEOConfig(n_step=1, log_interval=max(1, steps // 8), diagnostics_states=500, compile_losses=compile_losses)
    config.value.steps = config.action_value.steps = steps
    return config


def compare(a: torch.nn.Module, b: torch.nn.Module) -> dict[str, float | bool]:
    sa, sb = a.state_dict(), b.state_dict()
    diffs = [float((sa[k].double() - sb[k].double()).abs().max()) if sa[k].numel() else 0.0 for k in sa]
    return {"bit_for_bit": all(torch.equal(sa[k], sb[k]) for k in sa), "max_abs_diff": max(diffs),
            "max_abs_param": max(float(v.double().abs().max()) for v in sa.values() if v.numel())}


def logged_steps(history: dict) -> dict[str, list[int]]:
    return {stage: [int(r["step"]) for r in rows] for stage, rows in history.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--steps", type=int, default=200, help="steps per YOEO stage and of BC")
    parser.add_argument("--compile", action="store_true", help="compile_losses=True for YOEO")
    args = parser.parse_args()
    dataset = contextual_bandit_dataset(num_samples=5000, seed=0)
    steps = args.steps
    report: dict[str, object] = {"device": args.device, "steps": steps, "torch": torch.__version__}
    if args.device.startswith("cuda"):
        report["gpu"] = torch.cuda.get_device_name()
    with tempfile.TemporaryDirectory() as root:
        kw = {"device": args.device, "progress": False}
        start = time.perf_counter()
        straight = train(dataset, yoeo_config(steps, args.compile), out_dir=Path(root) / "y-straight", **kw)
        report["yoeo_straight_s"] = time.perf_counter() - start
        out = Path(root) / "y-split"
        start = time.perf_counter()
        calls = [train(dataset, yoeo_config(steps, args.compile), out_dir=out, stop_after_steps=steps // 2 + 7, **kw)]
        calls.append(train(dataset, None, out_dir=out, resume=True, time_limit_s=0, **kw))
        calls.append(train(dataset, None, out_dir=out, resume=True, stop_after_steps=steps, **kw))
        calls.append(train(dataset, None, out_dir=out, resume=True, **kw))
        report["yoeo_split_s"] = time.perf_counter() - start
        report["yoeo_calls"] = [(c.stop_reason, c.steps) for c in calls]
        report["yoeo"] = compare(calls[-1].learner, straight.learner)
        report["yoeo_same_logged_steps"] = logged_steps(calls[-1].history) == logged_steps(straight.history)
        report["yoeo_final_losses"] = {
            "straight": {s: {k: v for k, v in straight.history[s][-1].items() if k.endswith("loss")}
                         for s in ("stage1", "stage2")},
            "resumed": {s: {k: v for k, v in calls[-1].history[s][-1].items() if k.endswith("loss")}
                        for s in ("stage1", "stage2")}}

        bc_config = BCConfig(steps=steps, log_interval=max(1, steps // 8))
        bc_straight = train_bc(dataset, bc_config, out_dir=Path(root) / "b-straight", **kw)
        out = Path(root) / "b-split"
        first = train_bc(dataset, bc_config, out_dir=out, stop_after_steps=steps // 3, **kw)
        bc_final = train_bc(dataset, None, out_dir=out, resume=True, **kw)
        report["bc_calls"] = [(first.stop_reason, first.steps_done), (bc_final.stop_reason, bc_final.steps_done)]
        report["bc"] = compare(bc_final.learner, bc_straight.learner)
        report["bc_same_logged_steps"] = ([int(r["step"]) for r in bc_final.history]
                                          == [int(r["step"]) for r in bc_straight.history])
        report["bc_dataset_mse"] = {"straight": bc_straight.dataset_mse, "resumed": bc_final.dataset_mse}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
