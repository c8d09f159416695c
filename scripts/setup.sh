#!/usr/bin/env bash
# Set up a fresh Debian/Ubuntu machine for dgql: the headless GL stack MuJoCo renders with, a
# virtual environment in .venv with dgql (editable) + the robot extra + dev tools, and a working
# headless OpenCV. Safe to run again: every step is idempotent, and on a ready .venv (the stamp
# written by the last full install matches pyproject.toml and the imports work) pip is skipped and
# it returns in seconds. DGQL_SETUP_FORCE=1 reinstalls anyway. Prints how long each step took.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
GL_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6"
# pynput (a robosuite dependency) builds evdev from source: it needs a C compiler and kernel headers.
BUILD_PACKAGES="gcc linux-libc-dev"
EXTRAS="robot,dev,minari,ray"
OPENCV="opencv-python-headless==4.11.0.86"
STAMP=.venv/.dgql-setup-stamp

setup_start=$(date +%s.%N)
step_start=$setup_start
# step_done NAME: print how long the step since the last call took, e.g. "setup: pip install -e .[...] 212.4 s".
step_done() {
  local now
  now=$(date +%s.%N)
  echo "setup: $1 $(awk -v a="$step_start" -v b="$now" 'BEGIN {printf "%.1f", b - a}') s"
  step_start=$now
}

# What a full install depends on: the package metadata, the extras and OpenCV pin above, the
# checkout's path (the install is editable) and the venv's Python.
stamp_value() {
  { cat pyproject.toml; echo "$EXTRAS $OPENCV $PWD"; .venv/bin/python -V 2>&1; } | sha256sum | cut -d' ' -f1
}

# The installed dgql is this checkout's (editable) and everything imports. -I keeps the checkout
# itself off sys.path, so the check sees what is installed, not the working directory.
imports_work() {
  .venv/bin/python -I -c "
import os, sys
import cv2, mujoco, robosuite, dgql_envs, dgql_sb3
sys.exit(os.path.dirname(os.path.dirname(os.path.realpath(dgql_envs.__file__))) != os.path.realpath('.'))
" >/dev/null 2>&1
}

missing=""
for package in $GL_PACKAGES $BUILD_PACKAGES; do
  dpkg -s "$package" >/dev/null 2>&1 || missing="$missing $package"
done
if [ -n "$missing" ]; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "setup: missing Debian packages:$missing; run as root or: sudo apt-get install$missing" >&2
    exit 1
  fi
  echo "setup: installing$missing"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing >/dev/null
  step_done "apt-get install$missing"
else
  step_done "Debian packages present"
fi

if [ "${DGQL_SETUP_FORCE:-0}" != 1 ] && [ -x .venv/bin/python ] && [ -f "$STAMP" ] \
  && [ "$(cat "$STAMP")" = "$(stamp_value)" ] && imports_work; then
  step_done "check .venv (pyproject.toml unchanged since the last install, imports work: pip skipped)"
  echo "setup: ready (.venv) in $(awk -v a="$setup_start" -v b="$(date +%s.%N)" 'BEGIN {printf "%.1f", b - a}') s"
  exit 0
fi
rm -f "$STAMP"
step_done "check .venv (a full install is needed)"

# A first install writes ~8 GB (.venv: PyPI's torch brings its CUDA libraries, ~4 GB of them) plus
# pip's unpacked wheels: refuse early, saying so, rather than fail half-way with "No space left".
NEED_GB=${DGQL_SETUP_NEED_GB:-10}
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  for dir in . "${TMPDIR:-/tmp}"; do
    free_gb=$(df -Pk "$dir" | awk 'NR == 2 {print int($4 / 1048576)}')
    if [ "$free_gb" -lt "$NEED_GB" ]; then
      echo "setup: $free_gb GB free on the disk holding $dir; a first install needs about $NEED_GB GB" \
        "(.venv ~8 GB + pip's temporary files). Free some space, or set DGQL_SETUP_NEED_GB lower to try anyway." >&2
      exit 1
    fi
  done
  step_done "disk space check"
fi

if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
  step_done "python -m venv .venv"
fi
.venv/bin/python -m pip install -q --upgrade pip
step_done "pip install --upgrade pip"
.venv/bin/python -m pip install -q -e ".[$EXTRAS]"
step_done "pip install -e .[$EXTRAS]"
# robosuite requires opencv-python, which writes the same cv2/ folder as opencv-python-headless:
# remove it, then reinstall the headless build over the gap (pip check will still name robosuite).
if .venv/bin/python -m pip show -q opencv-python >/dev/null 2>&1; then
  .venv/bin/python -m pip uninstall -y -q opencv-python
  .venv/bin/python -m pip install -q --force-reinstall --no-deps "$OPENCV"
  step_done "replace opencv-python with $OPENCV"
fi
imports_work || { echo "setup: the install is incomplete (cv2/mujoco/robosuite/dgql import failed)" >&2; exit 1; }
stamp_value >"$STAMP"
step_done "import check"
echo "setup: ready (.venv) in $(awk -v a="$setup_start" -v b="$(date +%s.%N)" 'BEGIN {printf "%.1f", b - a}') s"
