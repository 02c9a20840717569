# session 20 (for the next GPU session): the training-step profile of issue 2's two queued stage-2 changes, one
# process, the shipped gemm table: weight-gradient row splits of the narrow (first) layers only
# (YOEOConfig.weight_grad_split_max_fan_in = 16: the Q ensemble's 14-input layer, whose dW ran as one 22.8 us
# CUTLASS kernel of 20 thread blocks over 2,100 rows per member) against none, and stage 2's gathers eager and
# compiled (ActionValueStep compile_gathers). Started in the background as soon as the code is in /tmp/code, so
# that it runs before a suite starts; the table and JSON land in /tmp/prof_split_gathers.*, which `poll.sh`
# prints and copies to $OUT:   bash docs/gpu-suite/split_gathers_bg.sh
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
pgrep -f "[p]rofile_training_step.py" > /dev/null && { echo "a profile is already running"; exit 0; }
setsid nohup timeout 400 python3 bench/profile_training_step.py --tf32 on --autotune table --weight-grad-splits 1 4 8 \
  --split-max-fan-in 16 --stage2-gathers eager compiled --json /tmp/prof_split_gathers.json \
  > /tmp/prof_split_gathers.txt 2>&1 < /dev/null &
sleep 2; echo "split/gathers profile started: $(date +%T)"
