# session 14's last call: wait until the train-suites have exited (or DEADLINE, seconds since 1970 on the device's
# clock), cut their float16 copies and return the suites (snapshots included, full tensors left out) as
# $OUT/results.tgz.*; then score every final copy and every snapshot on warp (100 episodes, time-boxed to LIMIT s)
# and return those evaluations as $OUT/evals.tgz:
#   bash docs/gpu-suite/curves_call.sh DEADLINE LIMIT /tmp/suite_hopper /tmp/suite_walker2d ...
DEADLINE=${1:?deadline}; LIMIT=${2:?limit}; shift 2
bash docs/gpu-suite/wait_cut.sh $DEADLINE "$@"
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
mkdir -p /tmp/results
end=$(( $(date +%s) + LIMIT ))
for s in "$@"; do
  left=$(( end - $(date +%s) )); [ $left -gt 20 ] || { echo "no time left for $s"; continue; }
  timeout $left python3 -m yoeo_policies.cli suite-evaluate $s --episodes 100 --backend warp --device cuda \
    --no-progress --storage-dtype float16 --snapshots 2>&1 | grep -v -i "dense-v1\|settotalmass\|^\s*$" \
    | tee -a /tmp/results/eval-$(basename $s).log | tail -25
done
cd /tmp && tar czf $OUT/evals.tgz results $(for s in "$@"; do echo ${s#/tmp/}/*/eval-float16 ${s#/tmp/}/*/snapshot-eval; done) 2>/dev/null
ls -la $OUT; date +%T
