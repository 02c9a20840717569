# session 10: progress of both suites and the warm-ups
for f in /tmp/suite.log /tmp/suite2.log; do [ -f $f ] && { echo "== $f"; tail -c 2000 $f | tr '\r' '\n' | grep -v '^\s*$' | tail -3; }; done
for f in /tmp/warm/*.log; do [ -f $f ] && echo "$f: $(tail -1 $f | cut -c1-120)"; done
python3 - <<'PY'
import csv, pathlib
for run in sorted(pathlib.Path("/tmp").glob("suite*/*/")):
    parts = []
    for stage in ("stage1", "stage2", "bc"):
        f = run / f"{stage}_metrics.csv"
        if f.exists():
            rows = list(csv.DictReader(open(f)))
            if rows: parts.append(f"{stage} {int(float(rows[-1]['step']))} @{float(rows[-1]['steps_per_second']):.0f}/s")
    print(run.parent.name, run.name, "; ".join(parts), "DONE" if (run / "checkpoint" / "model.safetensors").exists() or (run / "model.safetensors").exists() else "")
PY
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader; date +%T
