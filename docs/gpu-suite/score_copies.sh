# the float16 copies of the given suites (default /tmp/suite) scored on warp, each time-boxed to LIMIT s (default
# 250); the evaluations returned (report and publish run on the CPU machine), then the rollout-graph CUDA test
LIMIT=${1:-250}; shift; [ $# -gt 0 ] || set -- /tmp/suite
ROOT=$PWD
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
mkdir -p /tmp/results
for s in "$@"; do
  timeout $LIMIT python3 -m yoeo_policies.cli suite-evaluate $s --episodes 100 --backend warp --device cuda --no-progress \
    --storage-dtype float16 2>&1 | grep -v -i "dense-v1\|settotalmass\|^\s*$" | tee -a /tmp/results/eval-$(basename $s).log | tail -30
done
cd /tmp && tar czf $OUT/evals.tgz results $(for s in "$@"; do echo ${s#/tmp/}/*/eval-float16; done) && ls -la $OUT
cd $ROOT && export PYTHONPATH=/tmp/site:$ROOT && ( [ $SECONDS -lt 200 ] && timeout 60 python -m pytest -q -p no:cacheprovider tests/test_eval_rollout_graph.py -k "nonparametric and cuda" 2>&1 | tail -5 | tee $OUT/pytest.txt ); date +%T
