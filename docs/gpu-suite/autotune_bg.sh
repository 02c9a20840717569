# session 15: start the training-step profile with Inductor's matmul autotuning (Triton templates with fused
# epilogues) in the background as soon as the code is in /tmp/code, so that its long compilation overlaps the carry
# calls; rows land in /tmp/prof_gemm.json as they finish (a later `--autotune off gemm` run in the same machine then
# finds Inductor's cache warm and times both on a quiet GPU):   bash docs/gpu-suite/autotune_bg.sh
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
pgrep -f "[p]rofile_training_step.py" > /dev/null && { echo "a profile is already running"; exit 0; }
setsid nohup python3 bench/profile_training_step.py --tf32 on --autotune gemm --steps 10 --json /tmp/prof_gemm.json \
  > /tmp/prof_gemm.txt 2>&1 < /dev/null &
sleep 2; echo "autotune profile started: $(date +%T)"
