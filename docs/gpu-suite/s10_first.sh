# session 10, when the budget is short: the first call carries .carry/tw (mujoco, gymnasium: what training and
# cutting float16 copies need; MuJoCo Warp is left out, scoring runs on the CPU machine) and the first data bin
mkdir -p /tmp/site && python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .carry/tw/*.whl 2>&1 | grep -v WARN
rm -rf /tmp/code && mkdir -p /tmp/code && cp -r yoeo_policies evaluation datasets bench docs pyproject.toml /tmp/code/
cd /tmp/code && PYTHONPATH=/tmp/site:/tmp/code python3 -c "import mujoco, gymnasium, torch; print('installed', mujoco.__version__, gymnasium.__version__, torch.__version__)"
cd - > /dev/null && bash docs/gpu-suite/recv.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
