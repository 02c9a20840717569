# here, after cut_copies.sh: unpack the returned suites into DEST (default runs/gpu) and score every run's float16
# copy for 100 episodes on the gymnasium backend, with the packs made here standing in for the device's /tmp/packs
#   bash docs/gpu-suite/score_here.sh FILES_AT_DIR [DEST]      (then yoeo suite-publish per suite)
set -e
DEST=${2:-runs/gpu}
mkdir -p $DEST && cat "${1:?the dir the results.tgz parts came back to}"/results.tgz.* | tar xz -C $DEST
for s in $DEST/suite_*/; do
  maps=$(python3 - $s <<'PY'
import json, sys
plan = json.load(open(sys.argv[1] + "suite_plan.json"))
print(" ".join(sorted({f"--dataset {r['dataset']}=pack:runs/packs/{r['dataset'].rsplit('/', 1)[-1]}" for r in plan["runs"]})))
PY
)
  OMP_NUM_THREADS=1 yoeo suite-evaluate $s --episodes 100 --backend gymnasium --storage-dtype float16 $maps --no-progress \
    2>&1 | grep -v -i "dense-v1\|settotalmass\|^\s*$" | tail -40
done
