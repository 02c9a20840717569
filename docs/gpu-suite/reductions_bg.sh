# session 23 (for the next GPU session): issue 2's stage-2 spread (0.298-0.311 ms) is the launch configuration
# Inductor times for the regulariser's small log-sum-exp reductions when they first run. Profile the default
# against Inductor's deterministic pick of one configuration per reduction, each with the library's logsumexp and
# with the log-sum-exp as element-wise ops (no reduction to pick for), four learners per process, in PROCS fresh
# processes (default 2; estimated 160 s each on an H100 from session 23's 38 s compilations, not yet measured), each with empty caches, in the background as soon as the
# code is in /tmp/code; `bash reductions_bg.sh poll` prints progress and copies the JSON and log to $OUT:
#   bash docs/gpu-suite/reductions_bg.sh [PROCS]      bash docs/gpu-suite/reductions_bg.sh poll
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
if [ "$1" = poll ]; then
  tail -20 /tmp/prof_reductions.txt; cp /tmp/prof_reductions.* "$OUT"/ 2>/dev/null
  pgrep -f "[p]rofile_processes.py" > /dev/null && echo running || echo finished; date +%T; exit 0
fi
pgrep -f "[p]rofile_processes.py|[p]rofile_training_step.py" > /dev/null && { echo "a profile is already running"; exit 0; }
setsid nohup timeout 900 python3 bench/profile_processes.py --processes ${1:-2} --json /tmp/prof_reductions.json -- \
  --tf32 on --autotune table --timed-steps 2000 --inductor-options default \
  test_configs.force_filter_reduction_configs=True --soft-bound logsumexp pointwise \
  > /tmp/prof_reductions.txt 2>&1 < /dev/null &
sleep 2; echo "reductions profile started: $(date +%T)"
