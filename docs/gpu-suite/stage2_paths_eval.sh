# after stage2_paths.sh: score each of its runs' final actor and non-parametric policy (warp, 100 episodes; BACKEND
# and EPISODES may say otherwise) and return the evaluations as $OUT/paths_eval.tgz:
#   bash docs/gpu-suite/stage2_paths_eval.sh [ROOT]      (PATHS: the runs; default: those stage2_paths.sh trained)
ROOT=$(realpath ${1:-/tmp/paths}); PATHS=${PATHS:-$(cd $ROOT && ls -d [ce]_[cen] 2>/dev/null)}
BACKEND=${BACKEND:-warp}; EPISODES=${EPISODES:-100}
[ -d /tmp/code ] && cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code; export PYTHONUNBUFFERED=1
for run in $PATHS; do
  for kind in actor nonparametric; do
    python3 -m yoeo_policies.cli evaluate $ROOT/$run --backend $BACKEND --episodes $EPISODES --policy-kind $kind \
      --out $ROOT/eval_${run}_$kind.json 2>&1 | grep -v -i "dense-v1\|settotalmass\|^\s*$" | tail -2
  done
done
cd $(dirname $ROOT) && tar czf $OUT/paths_eval.tgz $(basename $ROOT)/eval_*.json; ls -la $OUT
