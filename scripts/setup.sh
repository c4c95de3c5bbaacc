#!/usr/bin/env bash
# One-time (and idempotent) set-up for keizoku: Debian run-time libraries the wheels need,
# a .venv, and an editable install with the dev extras. Fast on the second run: every step
# checks first and does nothing when it is already done.
set -euo pipefail
cd "$(dirname "$0")/.."

# Run-time libraries of the wheels: open3d needs libusb; MuJoCo's headless (EGL) rendering
# needs libEGL/libGL and Mesa's software drivers.
DEB_PACKAGES=(libusb-1.0-0 libegl1 libgl1 libgl1-mesa-dri libegl-mesa0 libgles2)
missing=()
for p in "${DEB_PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi

# Reinstall only when pyproject.toml changed since the last successful install.
stamp=.venv/.keizoku-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup: installing keizoku (editable, dev extras) into .venv"
  .venv/bin/python -m pip install -q -e '.[dev]'
  touch "$stamp"
fi
