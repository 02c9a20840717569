# float16 copies scored on warp (time-boxed); return the evaluations only (report and publish run on the CPU machine)
ROOT=$PWD
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
mkdir -p /tmp/results
timeout 250 python -m yoeo_policies.cli suite-evaluate /tmp/suite --episodes 100 --backend warp --device cuda --no-progress --storage-dtype float16 2>&1 | grep -v -i "dense-v1\|settotalmass\|^\s*$" | tee /tmp/results/eval.log | tail -40
cd /tmp && tar czf $OUT/evals.tgz results suite/*/eval-float16 && ls -la $OUT
cd $ROOT && export PYTHONPATH=/tmp/site:$ROOT && ( [ $SECONDS -lt 200 ] && timeout 60 python -m pytest -q -p no:cacheprovider tests/test_eval_rollout_graph.py -k "nonparametric and cuda" 2>&1 | tail -5 | tee $OUT/pytest.txt ); date +%T
