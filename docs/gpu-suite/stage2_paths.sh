# What makes the eager runs' actors saturate (docs/gpu-suite/README.md, the plan). Seed 3's run to the end of its
# stage 1 twice, compiled (the default) and eager (--compile-losses off, with CUDA graphs, as the eager suites of
# 2026-12-21/22 ran). Then stage 2 (a snapshot every SNAP steps) resumed from those two resume points in five ways:
# from the compiled stage 1 compiled, eager, and eager without CUDA graphs; from the eager stage 1 eager and
# compiled. Each run is its own process, the five at once; then every run's saturation at each snapshot
# (bench/actor_saturation_snapshots.py) goes to ROOT/saturation.txt. Run from a checkout (or /tmp/code):
#   DATA=pack:/tmp/packs/halfcheetah-medium DEVICE=cuda ROOT=/tmp/paths bash docs/gpu-suite/stage2_paths.sh
# (defaults: those, with STEPS1=200000 STEPS2=100000 SNAP=25000; a CPU dry run: DEVICE=cpu and a few steps)
set -u
DATA=${DATA:-pack:/tmp/packs/halfcheetah-medium}; DEVICE=${DEVICE:-cuda}; ROOT=${ROOT:-/tmp/paths}
STEPS1=${STEPS1:-200000}; STEPS2=${STEPS2:-100000}; SNAP=${SNAP:-25000}
mkdir -p $ROOT
train() { python3 -m yoeo_policies.cli train --dataset $DATA --device $DEVICE --checkpoint-interval 1e9 "$@"; }
first="--seed 3 --value-steps $STEPS1 --q-steps $STEPS2 --snapshot-interval $SNAP --stop-after-steps $STEPS1"
train --out $ROOT/base_c $first > $ROOT/base_c.log 2>&1 &
train --out $ROOT/base_e $first --compile-losses off > $ROOT/base_e.log 2>&1 &
wait
for run in c_c c_e c_n; do cp -r $ROOT/base_c $ROOT/$run; done
for run in e_e e_c; do cp -r $ROOT/base_e $ROOT/$run; done
train --out $ROOT/c_c --resume > $ROOT/c_c.log 2>&1 &
train --out $ROOT/c_e --resume --compile-losses off > $ROOT/c_e.log 2>&1 &
train --out $ROOT/c_n --resume --compile-losses off --capture none > $ROOT/c_n.log 2>&1 &
train --out $ROOT/e_e --resume > $ROOT/e_e.log 2>&1 &
train --out $ROOT/e_c --resume --compile-losses on > $ROOT/e_c.log 2>&1 &
wait
how() { python3 -c "import json, sys; c = json.load(open(sys.argv[1])); print('compiled' if c['compiled_losses'] else 'eager', 'losses, capture', c['yoeo']['capture'])" $1/train_config.json; }
for run in c_c c_e c_n e_e e_c; do
  echo "== $run: stage 1 $(how $ROOT/base_${run:0:1}); stage 2 $(how $ROOT/$run)"
  python3 bench/actor_saturation_snapshots.py $ROOT/$run --dataset $DATA --json $ROOT/saturation_$run.json 2>/dev/null
done > $ROOT/saturation.txt
cat $ROOT/saturation.txt
