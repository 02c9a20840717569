# Profile the training step in the background (longer than a call with `gemm`'s autotuning), on empty Inductor and
# Triton caches, with Inductor's fusion log; run after carry_call.sh:
#   bash docs/gpu-suite/profile_bg.sh "table gemm"   start (a no-op while it runs)
#   bash docs/gpu-suite/profile_bg.sh poll           progress; copies the profile and logs to $OUT
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1 && mkdir -p /tmp/prof
if [ "$1" = poll ]; then
  grep -E "^stage|^\|" /tmp/prof/prof.txt; cp /tmp/prof/prof.json /tmp/prof/prof.txt "$OUT"/ 2>/dev/null
  gzip -c /tmp/prof/fusion.log > "$OUT"/fusion.log.gz 2>/dev/null
  pgrep -f "[p]rofile_training_step.py" > /dev/null && echo running || echo finished; date +%T; exit 0
fi
pgrep -f "[p]rofile_training_step.py" > /dev/null && { echo "already running"; exit 0; }
rm -rf /tmp/prof/ind /tmp/prof/tri
setsid nohup bash -c "TORCHINDUCTOR_CACHE_DIR=/tmp/prof/ind TRITON_CACHE_DIR=/tmp/prof/tri TORCH_LOGS=fusion \
  python3 bench/profile_training_step.py --tf32 on --autotune $1 --json /tmp/prof/prof.json \
  > /tmp/prof/prof.txt 2> /tmp/prof/fusion.log" > /dev/null 2>&1 < /dev/null &
sleep 2; echo "profile ($1) started: $(date +%T)"
