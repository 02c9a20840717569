# the call that starts the machine (carry .carry/c1 and .carry/s9): the first data bin, the gym wheels, and the
# training-step profile with the weight-gradient splits started in the background (read by later calls)
bash docs/gpu-suite/recv.sh
mkdir -p /tmp/site && python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .carry/s9/gym/*.whl 2>&1 | grep -v WARN
rm -rf /tmp/prof && mkdir -p /tmp/prof && cp -r bench yoeo_policies /tmp/prof/
cd /tmp/prof && export PYTHONPATH=/tmp/site:/tmp/prof PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader
setsid nohup timeout 500 python bench/profile_training_step.py --tf32 on --weight-grad-splits 1 2 4 8 --steps 10 --json /tmp/prof.json > /tmp/prof.txt 2>&1 < /dev/null &
sleep 5; date +%T; tail -3 /tmp/prof.txt
