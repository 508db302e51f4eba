#!/usr/bin/env bash
# One-time set-up on a fresh Debian machine: EGL libraries for headless rendering,
# a virtual environment in .venv, and the project installed into it. Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."

egl_pkgs="libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libglu1-mesa libopengl0 libgbm1"
missing=""
for p in $egl_pkgs; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  echo "[setup] installing Debian packages for headless EGL rendering:$missing"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
fi

PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  "$PY" -m venv .venv
fi
stamp=.venv/.nolo-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "[setup] installing nolo and its dependencies into .venv (first time: a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip
  # torch and torchvision first, as a pair that imports together
  .venv/bin/python -c "import torch, torchvision" 2>/dev/null || \
    .venv/bin/python -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
  .venv/bin/python -m pip install -q -e ".[dev]"
  touch "$stamp"
fi
