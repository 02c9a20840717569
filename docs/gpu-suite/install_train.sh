# the 6th wheel part: install MuJoCo Warp and the rest, start the suite, then the kernel warm-ups in the background
cp .devw6/part* /tmp/devw/ && mkdir -p /tmp/devw/whl && cat /tmp/devw/part? | tar x -C /tmp/devw/whl || exit 3
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/devw/whl/*.whl 2>&1 | grep -v WARN
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .devw6/pz/*.whl .carry/s7/gym/*.whl 2>&1 | grep -v WARN
test -d /tmp/site/warp && test -d /tmp/site/mujoco || { echo "install failed"; exit 3; }
bash .carry/s9/train.sh
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
mkdir -p /tmp/warm
for t in HalfCheetah-v5 Hopper-v5 Walker2d-v5; do
  setsid nohup python docs/gpu-suite/warmup.py $t > /tmp/warm/$t.log 2>&1 < /dev/null &
done
date +%T
