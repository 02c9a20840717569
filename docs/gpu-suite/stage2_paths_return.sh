# after stage2_paths_bg.sh: the saturation tables, logs, configs, metrics and diagnostics as $OUT/paths.tgz (the
# runs' checkpoints and snapshots stay on the device)
cat /tmp/paths/saturation.txt 2>/dev/null || { echo "not done:"; tail -c 200 /tmp/paths/*.log; }
cd /tmp && tar czf $OUT/paths.tgz paths/saturation* paths/*.log paths/*/train_config.json paths/*/stage*_metrics.csv \
  paths/*/diagnostics.json 2>/dev/null; ls -la $OUT
