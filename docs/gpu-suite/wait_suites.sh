# wait until every train-suite on the device has exited, or until DEADLINE (seconds since 1970 on the device's
# clock), then say which came first:   bash docs/gpu-suite/wait_suites.sh DEADLINE
DEADLINE=${1:?deadline (epoch seconds)}
# the bracket keeps pgrep from matching this script's own command line
while pgrep -f "[y]oeo_policies.cli train-suite" > /dev/null && [ $(date +%s) -lt $DEADLINE ]; do sleep 5; done
echo "suites done or deadline: $(date +%s), still running: $(pgrep -fc '[y]oeo_policies.cli train-suite')"
