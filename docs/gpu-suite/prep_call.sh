# after the 6th wheel part: install, start every task's warm-up in the background, then the CUDA tests
set -x
cp .devw6/part* /tmp/devw/ && mkdir -p /tmp/devw/whl && cat /tmp/devw/part? | tar x -C /tmp/devw/whl || exit 3
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/devw/whl/*.whl || exit 3
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .devw6/pz/*.whl .carry/s7/gym/*.whl
set +x
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader
mkdir -p /tmp/warm
for t in AdroitHandDoor-v1 FrankaKitchen-v1 AdroitHandPen-v1 AdroitHandHammer-v1 AdroitHandRelocate-v1 HalfCheetah-v5 Hopper-v5 Walker2d-v5; do
  setsid nohup python docs/gpu-suite/warmup.py $t > /tmp/warm/$t.log 2>&1 < /dev/null &
done
timeout 150 python -m pytest -q -p no:cacheprovider tests/test_eval_rollout_graph.py tests/test_policies.py -k "cuda or capture" 2>&1 | tail -25 | tee $OUT/pytest.txt
date +%T; tail -n 2 /tmp/warm/*.log
