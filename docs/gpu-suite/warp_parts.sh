# session 14: the MuJoCo Warp wheels (warp-lang, mujoco-warp, typing-extensions) travel as N tar parts
# (.carry/w1/part0, .carry/w2/part1, ...); each call copies what it carries to /tmp/wparts, and once all N are there
# they are installed into /tmp/site (next to the .carry/tw* wheels) and the given tasks' kernels start compiling in
# the background (warmup.py, logs in /tmp/warm/):   bash docs/gpu-suite/warp_parts.sh N [TASK ...]
N=$1; shift
mkdir -p /tmp/wparts && for d in .carry/w*/; do [ -d "$d" ] && cp -n $d/part* /tmp/wparts/; done
n=$(ls /tmp/wparts/part? 2>/dev/null | wc -l); echo "have $n of $N warp wheel parts"; [ "$n" -lt "$N" ] && exit 0
if [ ! -d /tmp/site/warp ]; then
  mkdir -p /tmp/wparts/whl && cat /tmp/wparts/part? | tar x -C /tmp/wparts/whl || exit 3
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/wparts/whl/*.whl 2>&1 | grep -v WARN
fi
cd /tmp/code && export PYTHONPATH=/tmp/site:/tmp/code PYTHONUNBUFFERED=1
python3 -c "import warp, mujoco_warp; print('installed warp', warp.__version__)"
mkdir -p /tmp/warm
for t in "$@"; do [ -e /tmp/warm/$t.log ] || setsid nohup python3 docs/gpu-suite/warmup.py $t > /tmp/warm/$t.log 2>&1 < /dev/null & done
date +%s
