# session 20: the training-step profile with stage 2's gathers eager and compiled (ActionValueStep's
# compile_gathers), one process, the shipped gemm table, started in the background as soon as the code is in
# /tmp/code so that it runs before the suite starts; the table and JSON land in /tmp/prof_gathers.*, which
# `poll.sh` prints:   bash docs/gpu-suite/gathers_bg.sh
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
pgrep -f "[p]rofile_training_step.py" > /dev/null && { echo "a profile is already running"; exit 0; }
setsid nohup timeout 300 python3 bench/profile_training_step.py --tf32 on --autotune table --stage2-gathers eager compiled \
  --json /tmp/prof_gathers.json > /tmp/prof_gathers.txt 2>&1 < /dev/null &
sleep 2; echo "gathers profile started: $(date +%T)"
