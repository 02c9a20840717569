# wait until the train-suites have exited (or DEADLINE, seconds since 1970 on the device's clock), then measure every
# run's actor saturation at each snapshot and at its end (bench/actor_saturation_snapshots.py on the run's dataset)
# and return the tables, the suites' logs and summaries and the runs' configs as $OUT/saturation.tgz:
#   bash docs/gpu-suite/saturation_call.sh DEADLINE /tmp/suite_pair /tmp/suite_huber_alone
# (session 30's plan: s30_plan_tdloss_pair.json and s30_plan_tdloss_huber_alone.json, each started by train_bg.sh)
DEADLINE=${1:?deadline (epoch seconds)}; shift
[ -n "$OUT" ] || { echo "no \$OUT"; exit 3; }
bash docs/gpu-suite/wait_suites.sh $DEADLINE
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
mkdir -p /tmp/saturation
for s in "$@"; do
  for run in $s/*/; do
    [ -f $run/train_config.json ] || continue
    name=$(basename $s)_$(basename $run); data=$(python3 -c "import json, sys; print(next(r['dataset'] for r in json.load(open(sys.argv[1]))['runs'] if r['name'] == sys.argv[2]))" $s/suite_plan.json $(basename $run))
    echo "== $name ($data)" | tee -a /tmp/saturation/saturation.txt
    python3 bench/actor_saturation_snapshots.py $run --dataset $data --json /tmp/saturation/$name.json 2>/dev/null \
      | tee -a /tmp/saturation/saturation.txt
    cp $run/train_config.json /tmp/saturation/$name.train_config.json
  done
  cp $s.log /tmp/saturation/ 2>/dev/null; cp $s/suite.json /tmp/saturation/$(basename $s).suite.json 2>/dev/null
done
tar czf $OUT/saturation.tgz -C /tmp saturation && ls -la $OUT; date +%T
