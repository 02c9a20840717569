# after the suite (no MuJoCo Warp on the device): cut every finished run's float16 slim copy, return the suite
# without the full checkpoints' tensors (they stay there; evaluation runs on the CPU machine from the copies)
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
python - <<'PY'
from yoeo_policies.suite_eval import read_suite
for run in read_suite("/tmp/suite", storage_dtype="float16"):
    if run.finished:
        run.cut_copy(); print("cut", run.name, run.status)
    else:
        print("NOT FINISHED", run.name, run.status)
PY
cp /tmp/suite.log /tmp/suite/
cd /tmp && tar czf /tmp/results.tgz --exclude='resume' --exclude='suite/*/checkpoint/model.safetensors' suite
ls -la /tmp/results.tgz; split -b 15M /tmp/results.tgz $OUT/results.tgz.; ls -la $OUT
