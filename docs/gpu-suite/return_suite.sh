# return running suites' directories (resume points, snapshots, logs) through $OUT, so that a released machine loses
# no more than the steps since their last resume point: each suite as a tar in parts of at most 16 MiB, with a
# manifest of the parts' sha256 (8 files and 64 MiB come back per call; a YOEO run mid-training is about 15 MiB,
# each snapshot 0.9; SNAPSHOTS=0 leaves the snapshots out).   bash docs/gpu-suite/return_suite.sh SUITE...
# (train_bg.sh with CKPT=<seconds> writes the resume points; restore_suite.sh puts a suite back on a new machine.)
[ -n "$OUT" ] || { echo "no \$OUT"; exit 3; }
for s in "$@"; do
  [ -d "$s" ] || { echo "no suite $s"; continue; }
  name=$(basename $s)
  tar cf - -C $(dirname $s) $([ "$SNAPSHOTS" = 0 ] && echo --exclude=snapshots) $name | split -b 16M -d - $OUT/$name.tar.part-
  (cd $OUT && sha256sum $name.tar.part-* > $name.tar.sha256)
done
total=$(du -cb $OUT/* 2>/dev/null | tail -1 | cut -f1); files=$(ls $OUT | wc -l)
[ $files -le 8 ] && [ $total -le 67108864 ] || echo "WARNING: $files files, $total bytes in \$OUT: more than comes back"
ls -la $OUT
