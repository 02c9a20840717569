# Record this GPU's gemm table in the background (yoeo gemm-table record: over 420 s on an H200 from an empty table, longer than a call), then
# profile the training step with it and without (`--autotune table off`) on empty Inductor and Triton caches.
# The table is saved after every matmul, so a machine lost mid-way leaves what was recorded; carry it back as
# GEMM_TABLE=path (relative to the carried tree) and the recording continues from it. Run after carry_call.sh:
#   bash docs/gpu-suite/gemm_table_bg.sh        start (a no-op while it runs)
#   bash docs/gpu-suite/gemm_table_bg.sh poll   progress; copies the table, logs and profile to $OUT
[ -n "$GEMM_TABLE" ] && GEMM_TABLE=$(realpath "$GEMM_TABLE")
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1 && mkdir -p /tmp/gemm yoeo_policies/gemm_tables
if [ "$1" = poll ]; then
  echo "autotuned matmuls: $(grep -c '^AUTOTUNE' /tmp/gemm/record.txt 2>/dev/null)"; grep -E "^stage|^continuing|^recording|table from" /tmp/gemm/*.txt
  grep -E "^\|" /tmp/gemm/prof.txt 2>/dev/null; cp /tmp/gemm/sm90.json /tmp/gemm/*.txt /tmp/gemm/prof.json "$OUT"/ 2>/dev/null
  pgrep -f "[g]emm-table record|[p]rofile_training_step.py" > /dev/null && echo running || echo finished; date +%T
  exit 0
fi
pgrep -f "[g]emm-table record|[p]rofile_training_step.py" > /dev/null && { echo "already running"; exit 0; }
[ -n "$GEMM_TABLE" ] && [ ! -f /tmp/gemm/sm90.json ] && cp "$GEMM_TABLE" /tmp/gemm/sm90.json
setsid nohup bash -c "TORCHINDUCTOR_CACHE_DIR=/tmp/gemm/inductor TRITON_CACHE_DIR=/tmp/gemm/triton \
    python3 -m yoeo_policies.cli gemm-table record --out /tmp/gemm/sm90.json > /tmp/gemm/record.txt 2>&1 \
  && cp /tmp/gemm/sm90.json yoeo_policies/gemm_tables/ \
  && TORCHINDUCTOR_CACHE_DIR=/tmp/gemm/inductor2 TRITON_CACHE_DIR=/tmp/gemm/triton2 \
    python3 bench/profile_training_step.py --tf32 on --autotune table off --json /tmp/gemm/prof.json \
    > /tmp/gemm/prof.txt 2>&1" > /dev/null 2>&1 < /dev/null &
sleep 2; echo "gemm table recording started: $(date +%T)"
