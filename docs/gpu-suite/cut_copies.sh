# after training: cut every finished run's float16 slim copy in the given suites (default /tmp/suite) and return the
# suites without the full checkpoints' tensors (they stay there; evaluation runs from the copies)
[ $# -gt 0 ] || set -- /tmp/suite
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
for s in "$@"; do python3 - $s <<'PY'
import sys
from yoeo_policies.suite_eval import read_suite
for run in read_suite(sys.argv[1], storage_dtype="float16"):
    if run.finished:
        run.cut_copy(); print("cut", sys.argv[1], run.name, run.status)
    else:
        print("NOT FINISHED", sys.argv[1], run.name, run.status)
PY
cp $s.log $s/; done
cd /tmp && tar czf /tmp/results.tgz --exclude='resume' --exclude='*/checkpoint/model.safetensors' "${@#/tmp/}"
ls -la /tmp/results.tgz; split -b 15M /tmp/results.tgz $OUT/results.tgz.; ls -la $OUT
