# wait (at most LIMIT s) until stage2_paths.sh has exited, then return its results as stage2_paths_return.sh does:
#   bash docs/gpu-suite/stage2_paths_wait.sh LIMIT
LIMIT=${1:?limit}; end=$(( $(date +%s) + LIMIT ))
while pgrep -f stage2_paths.sh > /dev/null && [ $(date +%s) -lt $end ]; do sleep 5; done
pgrep -f stage2_paths.sh > /dev/null && echo "stage2_paths.sh still running after $LIMIT s"
for f in /tmp/paths/*.log; do echo "$f: $(tr '\r' '\n' < $f | grep -E '^stage[12]:' | tail -1 | cut -c1-100)"; done
bash docs/gpu-suite/stage2_paths_return.sh
