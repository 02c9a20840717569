# return finished runs' full checkpoints (Y, Q, actor and optimiser state: 8.7 MB on halfcheetah), which
# cut_copies.sh leaves out, so that CPU experiments here can start stage 2 from the same Y:
#   bash docs/gpu-suite/return_full.sh /tmp/suite_X/RUN [...]
for run in "$@"; do
  [ -f $run/checkpoint/model.safetensors ] || { echo "no full checkpoint in $run"; exit 3; }
  tar czf $OUT/full-$(basename $run).tgz -C $(dirname $run) $(basename $run)/checkpoint $(basename $run)/train_config.json
done
ls -la $OUT
