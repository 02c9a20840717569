# the last call of a GPU session: wait until every train-suite has exited (or until DEADLINE, seconds since 1970 on
# the device's clock), print each suite's summary, then cut_copies.sh the suites:
#   bash docs/gpu-suite/wait_cut.sh DEADLINE /tmp/suite_hopper /tmp/suite_adroit_a ...
DEADLINE=${1:?deadline (epoch seconds)}; shift
# the bracket keeps pgrep from matching this script's own command line
while pgrep -f "[y]oeo_policies.cli train-suite" > /dev/null && [ $(date +%s) -lt $DEADLINE ]; do sleep 5; done
echo "suites done or deadline: $(date +%s), still running: $(pgrep -fc '[y]oeo_policies.cli train-suite')"
for s in "$@"; do echo "== $s"; tail -c 2000 $s.log | tr '\r' '\n' | grep -v -i "dense-v1\|settotalmass\|^\s*$" | tail -8; done
bash docs/gpu-suite/cut_copies.sh "$@" 2>&1 | grep -v -i "dense-v1\|settotalmass\|^\s*$" | tail -40
