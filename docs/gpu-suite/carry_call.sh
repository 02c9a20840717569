# every carry call: install the carried wheel dirs (.carry/tw*) not installed yet, copy the code to /tmp/code once
# (REFRESH=1: again), and copy the carried pack parts (.carry/cN/) into /tmp/packs:  bash docs/gpu-suite/carry_call.sh
mkdir -p /tmp/site
for d in .carry/tw*/; do
  [ -d "$d" ] || continue; n=$(basename $d); [ -f /tmp/site/.installed-$n ] && continue
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site $d*.whl 2>&1 | grep -v WARN
  touch /tmp/site/.installed-$n && echo "installed $n"
done
if [ ! -d /tmp/code/yoeo_policies ] || [ -n "$REFRESH" ]; then
  echo "carried tree (MiB, without .carry): $(du -sm --exclude=.carry . | cut -f1); registry files carried: $(find yoeo_policies/pretrained -type f 2>/dev/null | wc -l)"
  rm -rf /tmp/code && mkdir -p /tmp/code && cp -r yoeo_policies evaluation datasets bench docs pyproject.toml /tmp/code/
  (cd /tmp/code && PYTHONPATH=/tmp/site:/tmp/code python3 -c "import mujoco, gymnasium, torch; print('code in /tmp/code:', mujoco.__version__, gymnasium.__version__, torch.__version__)")
fi
bash docs/gpu-suite/recv.sh; date +%s
