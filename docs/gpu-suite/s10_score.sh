# session 10: the float16 copies of the given suites scored on warp (time-boxed); the evaluations returned
LIMIT=$1; shift
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
mkdir -p /tmp/results
for s in "$@"; do
  timeout $LIMIT python3 -m yoeo_policies.cli suite-evaluate $s --episodes 100 --backend warp --device cuda --no-progress \
    --storage-dtype float16 2>&1 | grep -v -i "dense-v1\|settotalmass\|^\s*$" | tee -a /tmp/results/eval-$(basename $s).log | tail -30
done
cd /tmp && tar czf $OUT/evals.tgz results $(for s in "$@"; do echo ${s#/tmp/}/*/eval-float16; done) && ls -la $OUT; date +%T
