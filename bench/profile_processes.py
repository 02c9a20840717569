"""The training-step profile in several fresh processes, each with empty Inductor and Triton caches, side by side.

Inductor times the candidate launch configurations of each small reduction when it first runs and keeps the
fastest it measured, so one process's step can be 0.298 ms and the next one's 0.311 (H100, 2026-12-22). One
process says little; this script runs ``bench/profile_training_step.py`` ``--processes`` times with the
arguments after ``--``, each process with its own empty caches (so no process reuses another's choices), and
prints, per profiled row, every process's wall ms per step and reduction kernels' time with their spread.

    python bench/profile_processes.py --processes 4 --json procs.json -- --tf32 on --autotune table \\
        --inductor-options default test_configs.force_filter_reduction_configs=True
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROW_KEY_FIELDS = ("stage", "gathers", "tf32", "autotune", "blas", "splits", "inductor_options", "soft_bound")


def row_key(row: dict[str, Any]) -> tuple[str, ...]:
    """What identifies a profiled row across processes (everything but its measurements)."""
    return tuple(str(row.get(field, "-")) for field in ROW_KEY_FIELDS)


def combine_processes(runs: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Rows of several processes' profiles (``runs[p]``: process ``p``'s rows) grouped by :func:`row_key`, in
    first-seen order: each with ``wall_ms`` and ``reduction_us`` per process and their min, median and max."""
    grouped: dict[tuple[str, ...], dict[str, Any]] = {}
    for process, rows in enumerate(runs):
        for row in rows:
            key = row_key(row)
            entry = grouped.setdefault(key, {**dict(zip(ROW_KEY_FIELDS, key)), "processes": [], "wall_ms": [],
                                             "reduction_us": []})
            entry["processes"].append(process)
            entry["wall_ms"].append(float(row["wall_ms"]))
            entry["reduction_us"].append(float(row.get("reduction_us", float("nan"))))
    for entry in grouped.values():
        for field in ("wall_ms", "reduction_us"):
            values = entry[field]
            entry[f"{field}_min"], entry[f"{field}_median"], entry[f"{field}_max"] = (
                min(values), statistics.median(values), max(values))
    return list(grouped.values())


def table(combined: list[dict[str, Any]]) -> list[str]:
    """Markdown lines: one row per profiled configuration, every process's wall ms and the spread."""
    lines = ["| stage | gathers | autotuned | weight-grad splits | Inductor options | soft bound | processes | wall "
             "ms/step, each process | median | max - min | reductions us/step, each process |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in combined:
        walls = " / ".join(f"{v:.3f}" for v in e["wall_ms"])
        reductions = " / ".join(f"{v:.1f}" for v in e["reduction_us"])
        lines.append(f"| {e['stage']} | {e['gathers']} | {e['autotune']} | {e['splits']} | {e['inductor_options']} | "
                     f"{e['soft_bound']} | {len(e['wall_ms'])} | {walls} | {e['wall_ms_median']:.3f} | "
                     f"{e['wall_ms_max'] - e['wall_ms_min']:.3f} | {reductions} |")
    return lines


def main() -> None:
    argv = sys.argv[1:]
    profile_args = argv[argv.index("--") + 1:] if "--" in argv else []
    own_args = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--processes", type=int, default=3, help="fresh processes to run (default 3)")
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds allowed per process")
    parser.add_argument("--json", default=None, help="write every process's rows and the combined rows here")
    args = parser.parse_args(own_args)
    if args.processes < 1:
        parser.error(f"--processes must be at least 1, got {args.processes}")
    if any(a == "--json" or a.startswith("--json=") for a in profile_args):
        parser.error("pass --json before '--': each process's JSON is written by this script")
    script = Path(__file__).resolve().parent / "profile_training_step.py"
    runs: list[list[dict[str, Any]]] = []
    combined: list[dict[str, Any]] = []
    for process in range(args.processes):
        with tempfile.TemporaryDirectory(prefix="yoeo-profile-") as scratch:
            out = Path(scratch) / "profile.json"
            env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": f"{scratch}/inductor",
                   "TRITON_CACHE_DIR": f"{scratch}/triton"}
            done = subprocess.run([sys.executable, str(script), *profile_args, "--json", str(out)], env=env,
                                  capture_output=True, text=True, timeout=args.timeout)
            if done.returncode != 0 or not out.is_file():
                sys.stderr.write(done.stdout[-2000:] + done.stderr[-4000:])
                raise SystemExit(f"process {process + 1} of {args.processes} failed (exit {done.returncode})")
            rows = json.loads(out.read_text())["rows"]
        runs.append(rows)
        walls = ", ".join(f"{r['stage']} {r['wall_ms']:.3f}" for r in rows)
        print(f"process {process + 1}/{args.processes}: {walls} ms/step", flush=True)
        combined = combine_processes(runs)
        if args.json:  # after every process, so that a run cut short keeps what it measured
            path = Path(args.json)
            path.with_suffix(".tmp").write_text(json.dumps({"profile_args": profile_args, "processes": runs,
                                                            "combined": combined}, indent=2))
            path.with_suffix(".tmp").replace(path)
    print()
    print("\n".join(table(combined)))


if __name__ == "__main__":
    main()
