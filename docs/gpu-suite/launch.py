"""Device-side driver for the issue-6 suite: calibrate the concurrent step rate, then train the real plan.

    python launch.py calib DS1,DS2,...            -> /tmp/calib.json  (20 runs: each DS x {yoeo, bc} x seeds)
    python launch.py real DS1,... WINDOW_S        -> /tmp/suite (steps sized so that the suite ends in WINDOW_S)
"""
import csv, json, statistics, subprocess, sys, time
from pathlib import Path

PY = [sys.executable, "-m", "yoeo_policies.cli"]


def plan(datasets, seeds, steps, bc_steps, prefix=""):
    runs = []
    for ds in datasets:
        for seed in seeds:
            runs.append({"name": f"{prefix}{ds}-yoeo-s{seed}", "dataset": f"pack:/tmp/packs/{ds}", "algorithm": "yoeo",
                         "seed": seed, "config": {"compile_losses": False, "value": {"steps": steps},
                                                  "action_value": {"steps": steps}}})
            runs.append({"name": f"{prefix}{ds}-bc-s{seed}", "dataset": f"pack:/tmp/packs/{ds}", "algorithm": "bc",
                         "seed": seed, "config": {"steps": bc_steps}})
    return {"runs": runs, "chunk_steps": 200}


def rates(out, stage):
    found = []
    for f in Path(out).glob(f"*/{stage}_metrics.csv"):
        rows = list(csv.DictReader(open(f)))
        if len(rows) >= 2:
            found.append(float(rows[-1]["steps_per_second"]))
    return found


mode, names = sys.argv[1], sys.argv[2].split(",")
if mode == "calib":
    seeds = [0, 1] if len(names) <= 5 else [0]
    Path("/tmp/calib_plan.json").write_text(json.dumps(plan(names, seeds, 1_000_000, 2_000_000, "cal-")))
    t0 = time.time()
    subprocess.run(PY + ["train-suite", "/tmp/calib_plan.json", "--out", "/tmp/calib", "--device", __import__("os").environ.get("DEV", "cuda"),
                         "--time-limit", sys.argv[3] if len(sys.argv) > 3 else "80", "--checkpoint-interval", "100000",
                         "--no-progress", "--overwrite"], check=True)
    r1, rb = rates("/tmp/calib", "stage1"), rates("/tmp/calib", "bc")
    out = {"runs": len(names) * len(seeds) * 2, "stage1_rates": r1, "bc_rates": rb,
           "rate": statistics.median(r1) if r1 else None, "wall_s": time.time() - t0}
    if out["rate"] is None:  # too few logged rows: the suite's own average (includes loading and capture)
        status = json.loads(Path("/tmp/calib/suite.json").read_text())
        out["rate"] = status["steps_per_second"] / out["runs"]
    Path("/tmp/calib.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))
else:
    window = float(sys.argv[3])
    cal = json.loads(Path("/tmp/calib.json").read_text())
    # the calibration ran cal['runs'] runs; the real suite runs 2 per dataset: per-run rate scales inversely
    rate = cal["rate"] * cal["runs"] / (2 * len(names))
    steps = int(window * rate / (2 * 1.12) // 5000 * 5000)
    steps = max(20_000, min(1_000_000, steps))
    Path("/tmp/suite_plan_in.json").write_text(json.dumps(plan(names, [0], steps, 2 * steps)))
    print(json.dumps({"steps_per_stage": steps, "bc_steps": 2 * steps, "rate_per_run": rate, "window_s": window}),
          flush=True)
    Path("/tmp/suite_steps.json").write_text(json.dumps({"steps_per_stage": steps, "rate_per_run": rate}))
    subprocess.run(PY + ["train-suite", "/tmp/suite_plan_in.json", "--out", "/tmp/suite", "--device", __import__("os").environ.get("DEV", "cuda"),
                         "--time-limit", str(int(window * 1.3)), "--checkpoint-interval", "100000"], check=True)
