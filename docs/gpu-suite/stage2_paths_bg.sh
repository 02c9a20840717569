# stage2_paths.sh on the device, in the background (log: /tmp/paths/run.log; /tmp/paths/saturation.txt when done):
#   bash docs/gpu-suite/stage2_paths_bg.sh
test -d /tmp/site/mujoco || { echo "wheels missing: machine was replaced"; exit 3; }
test -f /tmp/packs/halfcheetah-medium/pack.json || { echo "pack halfcheetah-medium missing"; exit 3; }
cp docs/gpu-suite/stage2_paths.sh /tmp/code/docs/gpu-suite/ && cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
mkdir -p /tmp/paths
setsid nohup bash docs/gpu-suite/stage2_paths.sh > /tmp/paths/run.log 2>&1 < /dev/null &
sleep 20; tail -c 300 /tmp/paths/base_c.log; echo; tail -c 300 /tmp/paths/base_e.log; echo; date +%s
