# session 10: wheel part K of N (carry .devwK); with all N parts there, install them into /tmp/site and copy the code
K=$1; N=$2
mkdir -p /tmp/devw && cp .devw$K/part* /tmp/devw/ || exit 3
n=$(ls /tmp/devw/part? 2>/dev/null | wc -l); echo "have $n of $N wheel parts"; [ "$n" -lt "$N" ] && exit 0
mkdir -p /tmp/devw/whl && cat /tmp/devw/part? | tar x -C /tmp/devw/whl || exit 3
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/devw/whl/*.whl 2>&1 | grep -v WARN
rm -rf /tmp/code && mkdir -p /tmp/code && cp -r yoeo_policies evaluation datasets bench docs pyproject.toml /tmp/code/
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
python3 -c "import warp, mujoco, mujoco_warp, gymnasium, gymnasium_robotics, torch; print('installed', warp.__version__, mujoco.__version__, torch.__version__)"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
