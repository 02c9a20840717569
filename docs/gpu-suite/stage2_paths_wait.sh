# wait (at most LIMIT s) until stage2_paths.sh has exited, then return its results as stage2_paths_return.sh does:
#   bash docs/gpu-suite/stage2_paths_wait.sh LIMIT
# (for its first 30 s it also waits while no saturation.txt is there: the background start may not show yet)
LIMIT=${1:?limit}; now=$(date +%s); end=$(( now + LIMIT )); grace=$(( now + 30 ))
running() { pgrep -f stage2_paths.sh > /dev/null || { [ ! -f /tmp/paths/saturation.txt ] && [ $(date +%s) -lt $grace ]; }; }
while running && [ $(date +%s) -lt $end ]; do sleep 5; done
pgrep -f stage2_paths.sh > /dev/null && echo "stage2_paths.sh still running after $LIMIT s"
for f in /tmp/paths/*.log; do echo "$f: $(tr '\r' '\n' < $f | grep -E '^stage[12]:' | tail -1 | cut -c1-100)"; done
bash docs/gpu-suite/stage2_paths_return.sh
