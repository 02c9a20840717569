# What makes the eager runs' actors saturate (docs/gpu-suite/README.md, the plan). One seed's run (SEED, default 3)
# to the end of its stage 1 twice, compiled (the default) and eager (--compile-losses off, with CUDA graphs, as the eager suites of
# 2026-12-21/22 ran). Then stage 2 (a snapshot every SNAP steps) resumed from those two resume points in five ways:
# from the compiled stage 1 compiled, eager, and eager without CUDA graphs; from the eager stage 1 eager and
# compiled. Each run is its own process, the five at once; then every run's saturation at each snapshot
# (bench/actor_saturation_snapshots.py) goes to ROOT/saturation.txt. Run from a checkout (or /tmp/code):
#   DATA=pack:/tmp/packs/halfcheetah-medium DEVICE=cuda ROOT=/tmp/paths bash docs/gpu-suite/stage2_paths.sh
# (defaults: those, with SEED=3 STEPS1=200000 STEPS2=100000 SNAP=25000 and PATHS="c_c c_e c_n e_e e_c", a subset of
# which may be named; a CPU dry run: DEVICE=cpu and a few steps)
set -u
DATA=${DATA:-pack:/tmp/packs/halfcheetah-medium}; DEVICE=${DEVICE:-cuda}; ROOT=${ROOT:-/tmp/paths}
SEED=${SEED:-3}; STEPS1=${STEPS1:-200000}; STEPS2=${STEPS2:-100000}; SNAP=${SNAP:-25000}; PATHS=${PATHS:-c_c c_e c_n e_e e_c}
declare -A how_run=([c_c]="" [c_e]="--compile-losses off" [c_n]="--compile-losses off --capture none" [e_e]=""
                    [e_c]="--compile-losses on")
for run in $PATHS; do
  [ -n "${how_run[$run]+set}" ] || { echo "unknown run $run in PATHS; known: ${!how_run[*]}"; exit 2; }
done
mkdir -p $ROOT
train() { python3 -m yoeo_policies.cli train --dataset $DATA --device $DEVICE --checkpoint-interval 1e9 "$@"; }
first="--seed $SEED --value-steps $STEPS1 --q-steps $STEPS2 --snapshot-interval $SNAP --stop-after-steps $STEPS1"
case " $PATHS" in *" c_"*) train --out $ROOT/base_c $first > $ROOT/base_c.log 2>&1 & ;; esac
case " $PATHS" in *" e_"*) train --out $ROOT/base_e $first --compile-losses off > $ROOT/base_e.log 2>&1 & ;; esac
wait
for run in $PATHS; do
  cp -r $ROOT/base_${run:0:1} $ROOT/$run
  train --out $ROOT/$run --resume ${how_run[$run]} > $ROOT/$run.log 2>&1 &
done
wait
how() { python3 -c "import json, sys; c = json.load(open(sys.argv[1])); print('compiled' if c['compiled_losses'] else 'eager', 'losses, capture', c['yoeo']['capture'])" $1/train_config.json; }
for run in $PATHS; do
  echo "== $run: stage 1 $(how $ROOT/base_${run:0:1}); stage 2 $(how $ROOT/$run)"
  python3 bench/actor_saturation_snapshots.py $ROOT/$run --dataset $DATA --json $ROOT/saturation_$run.json 2>/dev/null
done > $ROOT/saturation.txt
cat $ROOT/saturation.txt
