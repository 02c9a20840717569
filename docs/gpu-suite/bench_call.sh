# One device call of the benchmarks (after the wheels are installed into /tmp/site): compile every task's kernels in
# parallel (background), profile the training step, then the warp rows of bench_evaluation.py for each task as soon
# as its kernels are compiled, and finally the tasks whose gymnasium rows need all CPU cores free.
# Results go to /tmp/bout, packed into $OUT/bench.tgz after every task (a call returns at most 8 files; one cut
# short still returns what it finished).
#   bash docs/gpu-suite/bench_call.sh "HalfCheetah-v5 Hopper-v5 Walker2d-v5" "AdroitHandDoor-v1 FrankaKitchen-v1"
# It runs the code in /tmp/code (carry_call.sh's copy, which holds the shipped registry when the first call carried
# the full tree). An empty task list ("") runs none. PROFILE_ARGS and EVAL_ARGS replace the profile's and the evaluation rows' options (below).
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
PROFILE_ARGS=${PROFILE_ARGS:-"--tf32 on --steps 10"}
EVAL_ARGS=${EVAL_ARGS:-"--policies trained --packed 1 4 16 --physics-steps 30 --rollout-graph on off"}
R=/tmp/bout; mkdir -p $R
pack() { cp /tmp/prof_gemm.* $R/ 2>/dev/null; tar czf $OUT/bench.tgz -C /tmp bout; }
warp_only=${1-"HalfCheetah-v5 Hopper-v5 Walker2d-v5"}
with_gym=${2-"AdroitHandDoor-v1 FrankaKitchen-v1 AdroitHandPen-v1 AdroitHandHammer-v1 AdroitHandRelocate-v1"}
mkdir -p /tmp/warm; nvidia-smi --query-gpu=name --format=csv,noheader
for t in $with_gym $warp_only; do  # (a warm-up started by an earlier call is not started again)
  [ -e /tmp/warm/$t.log ] || setsid nohup python docs/gpu-suite/warmup.py $t > /tmp/warm/$t.log 2>&1 < /dev/null &
done
if [ -z "$NO_PROFILE" ]; then  # NO_PROFILE=1: the training profile ran in an earlier call
  # autotune_bg.sh's profile, if running, gets PROFILE_WAIT more seconds (default 240), then is stopped
  waited=0; while pgrep -f "[p]rofile_training_step.py" > /dev/null && [ $waited -lt ${PROFILE_WAIT:-240} ]; do
    sleep 2; waited=$((waited + 2)); done
  pkill -f "[p]rofile_training_step.py" && echo "autotune profile stopped after waiting $waited s"; pack
  python bench/profile_training_step.py $PROFILE_ARGS --json $R/prof.json > $R/prof.txt 2>&1
  grep -v Warn $R/prof.txt | tail -24; date +%T
fi
row() { grep -E "^[A-Z][A-Za-z0-9]+-v[0-9]|graph_error" $1 | cut -c1-200; }
for t in $warp_only; do
  while pgrep -f "warmup.py $t" > /dev/null; do sleep 1; done
  python bench/bench_evaluation.py $EVAL_ARGS --tasks $t --backends warp \
    --json $R/eval_$t.json > $R/eval_$t.txt 2>&1; row $R/eval_$t.txt; pack; date +%T
done
while pgrep -f warmup.py > /dev/null; do sleep 1; done
for t in $with_gym; do
  python bench/bench_evaluation.py $EVAL_ARGS --tasks $t \
    --json $R/eval_$t.json > $R/eval_$t.txt 2>&1; row $R/eval_$t.txt; pack; date +%T
done
cat /tmp/warm/*.log
