# the last call of a GPU session: wait until every train-suite has exited (or until DEADLINE, seconds since 1970 on
# the device's clock), print each suite's summary, then cut_copies.sh the suites:
#   bash docs/gpu-suite/wait_cut.sh DEADLINE /tmp/suite_hopper /tmp/suite_adroit_a ...
DEADLINE=${1:?deadline (epoch seconds)}; shift
bash docs/gpu-suite/wait_suites.sh $DEADLINE
for s in "$@"; do echo "== $s"; tail -c 2000 $s.log | tr '\r' '\n' | grep -v -i "dense-v1\|settotalmass\|^\s*$" | tail -8; done
bash docs/gpu-suite/cut_copies.sh "$@" 2>&1 | grep -v -i "dense-v1\|settotalmass\|^\s*$" | tail -40
