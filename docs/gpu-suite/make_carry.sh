# Build the git-ignored carry dirs for a GPU session from PyPI (a new checkout has none): the wheel dirs .carry/tw
# (mujoco, gymnasium and what gym.make imports), .carry/tw2 (gymnasium-robotics, pettingzoo), .carry/tw3
# (matplotlib and its dependencies), and the MuJoCo Warp wheels as one tar split into .carry/w1..w3 (49 MiB parts:
# each travels alone). Wheels are for the device's CPython 3.12.   bash docs/gpu-suite/make_carry.sh
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
plat=(--only-binary=:all: --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64
      --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform any)
get() { dir=$1; shift; rm -rf "$dir"; python3 -m pip download -q --no-deps "${plat[@]}" -d "$dir" "$@" 2>&1 | grep -v '^WARNING' || true; }
mkdir -p .carry
get .carry/tw mujoco==4.2.0 mujoco-core==4.2.0 gymnasium==1.4.0 farama-notifications cloudpickle glfw imageio pillow packaging
get .carry/tw2 gymnasium-robotics==1.4.2 pettingzoo==1.28.0
get .carry/tw3 matplotlib contourpy cycler fonttools kiwisolver pyparsing python-dateutil six
work=$(mktemp -d)
get "$work/whl" warp-lang==1.20.1 mujoco-warp==4.2.0 typing-extensions
tar cf "$work/warp.tar" -C "$work/whl" . && split -b 49M -d -a 1 "$work/warp.tar" "$work/part"
rm -rf .carry/w[0-9]; i=0
for p in "$work"/part?; do i=$((i+1)); mkdir -p .carry/w$i; mv "$p" .carry/w$i/; done
rm -rf "$work"
du -sh .carry/*
