# start one train-suite in the background:  bash train_bg.sh PLAN OUT END_EPOCH [TASK ...]
# --finish-by ends the runs' last stages at END_EPOCH (seconds since 1970, the device's clock) and --time-limit stops
# the suite 150 s later; medium-expert packs are first assembled from the carried medium and expert packs; TASKs get
# their MuJoCo Warp kernels compiled in the background for the evaluation that follows. CKPT=<seconds> writes every
# run's resume point that often (default: never), for return_suite.sh to send back; RESUME=1 continues a suite that
# restore_suite.sh put back
PLAN=$1; OUT_DIR=$2; END=$3; shift 3; CKPT=${CKPT:-100000}; RESUME=${RESUME:+--resume}
test -d /tmp/site/mujoco || { echo "wheels missing: machine was replaced"; exit 3; }
cp docs/gpu-suite/*.json /tmp/code/docs/gpu-suite/ && cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
for ds in $(python3 -c "import json,sys; print(' '.join(sorted({r['dataset'][len('pack:/tmp/packs/'):] for r in json.load(open(sys.argv[1]))['runs']})))" $PLAN); do
  case $ds in *-medium-expert) e=${ds%-medium-expert}
    [ -f /tmp/packs/$ds/pack.json ] || python3 -m yoeo_policies.cli datasets pack yoeo-gen/$e/medium-expert-v0 \
      --from pack:/tmp/packs/$e-medium pack:/tmp/packs/$e-expert --out /tmp/packs/$ds --part-mib 60 2>&1 | tail -2 ;;
  esac
  [ -f /tmp/packs/$ds/pack.json ] || { echo "pack $ds missing"; exit 3; }
done
FINISH=$(( END - $(date +%s) )); [ $FINISH -gt 60 ] || { echo "END is only $FINISH s away"; exit 3; }
echo "finish by $FINISH s, time limit $((FINISH + 150)) s"
setsid nohup python3 -m yoeo_policies.cli train-suite $PLAN --out $OUT_DIR --device cuda --finish-by $FINISH \
  --time-limit $((FINISH + 150)) --checkpoint-interval $CKPT $RESUME --no-progress > $OUT_DIR.log 2>&1 < /dev/null &
mkdir -p /tmp/warm
for t in "$@"; do setsid nohup python3 docs/gpu-suite/warmup.py $t > /tmp/warm/$t.log 2>&1 < /dev/null & done
sleep 15; tail -5 $OUT_DIR.log; date +%s
