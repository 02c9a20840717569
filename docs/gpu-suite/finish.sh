cd /tmp/code; export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
for i in $(seq 400); do pgrep -f "suite_plan_in.json" >/dev/null || break; sleep 1; done
python3 - <<'PY' > /tmp/finish_cmds.txt
import json, pathlib
for run in sorted(pathlib.Path("/tmp/suite").glob("*/resume/state.json")):
    s = json.loads(run.read_text()); d = run.parent.parent; steps = s.get("progress", {}).get("steps", {})
    ds = "pack:/tmp/packs/" + d.name.rsplit("-", 2)[0]
    if "bc" in steps:
        print(f"python -m yoeo_policies.cli train --algorithm bc --dataset {ds} --out {d} --resume --steps {steps['bc']} --device cuda > {d}/finish.log 2>&1")
    else:
        print(f"python -m yoeo_policies.cli train --dataset {ds} --out {d} --resume --value-steps {steps['stage1']} --q-steps {steps['stage2']} --device cuda > {d}/finish.log 2>&1")
PY
cat /tmp/finish_cmds.txt | cut -c1-200
cat /tmp/finish_cmds.txt | xargs -P 20 -I{} timeout 90 bash -c "{}"
python3 - <<'PY'
import pathlib
from yoeo_policies.checkpoint import slim_checkpoint
for ck in sorted(pathlib.Path("/tmp/suite").glob("*/checkpoint")):
    try:
        slim_checkpoint(ck, pathlib.Path("/tmp/slim") / ck.parent.name); print("slim", ck.parent.name)
    except Exception as e:
        print("SLIM FAILED", ck, e)
PY
tail -n 3 /tmp/suite/*/finish.log | cut -c1-160 | tail -40
cd /tmp && tar czf /tmp/slim.tgz --exclude='suite/*/resume' --exclude='suite/*/checkpoint' slim suite suite_steps.json calib.json suite.log && ls -la /tmp/slim.tgz && split -b 15M /tmp/slim.tgz $OUT/slim.tgz. && ls -la $OUT
