# progress of the background jobs: logs, every suite's runs (/tmp/suite*/), the warm-ups, the GPU
for f in /tmp/warmup.log /tmp/calib.log /tmp/prof_split_gathers.txt /tmp/suite*.log; do [ -f $f ] && { echo "== $f"; tail -c 3000 $f | tr '\r' '\n' | grep -v '^\s*$' | tail -6; }; done
for f in /tmp/warm/*.log; do [ -f $f ] && echo "$f: $(tail -1 $f | cut -c1-120)"; done
[ -f /tmp/calib.json ] && cat /tmp/calib.json | head -c 600
python3 - <<'PY'
import csv, pathlib
for run in sorted(pathlib.Path("/tmp").glob("suite*/*/")):
    parts = []
    for stage in ("stage1", "stage2", "bc"):
        f = run / f"{stage}_metrics.csv"
        if f.exists():
            rows = list(csv.DictReader(open(f)))
            if rows: parts.append(f"{stage} {int(float(rows[-1]['step']))} @{float(rows[-1]['steps_per_second']):.0f}/s")
    done = (run / "model.safetensors").exists() or (run / "checkpoint" / "model.safetensors").exists()
    print(run.parent.name, run.name, "; ".join(parts), "DONE" if done else "")
PY
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader; date +%T
[ -n "$OUT" ] && cp /tmp/prof_split_gathers.* $OUT/ 2>/dev/null; true
