#!/usr/bin/env bash
# Set up a fresh Debian/Ubuntu machine for dgql: the headless GL stack MuJoCo renders with, a
# virtual environment in .venv with dgql (editable) + the robot extra + dev tools, and a working
# headless OpenCV. Safe to run again: every step is idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
GL_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6"
# pynput (a robosuite dependency) builds evdev from source: it needs a C compiler and kernel headers.
BUILD_PACKAGES="gcc linux-libc-dev"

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
fi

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
fi

[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[robot,dev,minari,ray]"
# robosuite requires opencv-python, which writes the same cv2/ folder as opencv-python-headless:
# remove it, then reinstall the headless build over the gap (pip check will still name robosuite).
if .venv/bin/python -m pip show -q opencv-python >/dev/null 2>&1; then
  .venv/bin/python -m pip uninstall -y -q opencv-python
  .venv/bin/python -m pip install -q --force-reinstall --no-deps "opencv-python-headless==4.11.0.86"
fi
.venv/bin/python -c "import cv2, mujoco, robosuite, dgql_envs, dgql_sb3" 2>/dev/null \
  || { echo "setup: the install is incomplete (cv2/mujoco/robosuite/dgql import failed)" >&2; exit 1; }
echo "setup: ready (.venv)"
