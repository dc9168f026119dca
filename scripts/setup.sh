#!/usr/bin/env bash
# Installs what peghole needs on a fresh Debian machine: the system library open3d loads
# (libusb-1.0-0) and every Python package into a virtual environment. With --dev also what the
# tests need: pytest and Ray (Python), headless Chromium (Debian) for the report test.
set -euo pipefail
VENV=${1:-.venv}
DEV=${2:-}
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
apt_packages=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || apt_packages+=(libusb-1.0-0)
if [ "$DEV" = "--dev" ] && ! command -v chromium >/dev/null 2>&1; then apt_packages+=(chromium); fi
if [ ${#apt_packages[@]} -gt 0 ]; then
  echo "[setup] installing Debian packages: ${apt_packages[*]}"
  $SUDO apt-get update -qq
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${apt_packages[@]}" >/dev/null
fi
if [ ! -x "$VENV/bin/python" ]; then
  PY=""
  for c in python3.11 python3; do
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then PY="$c"; break; fi
  done
  if [ -z "$PY" ]; then
    echo "[setup] peghole needs Python 3.11 (its pinned wheels: open3d, mujoco, torch); found: $(python3 --version 2>&1)." >&2
    echo "[setup] install python3.11 (Debian: apt-get install python3.11 python3.11-venv) and run again" >&2
    exit 2
  fi
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
if [ "$DEV" = "--dev" ]; then
  "$VENV/bin/python" -m pip install -q -e ".[dev]"
else
  "$VENV/bin/python" -m pip install -q -e ".[sim]"   # the core (perception) and the simulated cells
fi
# the 1 kHz loop's kernels (numba, peghole/control/kernels.py) compiled once into numba's cache
# (next to the source, or NUMBA_CACHE_DIR): ~30 s of CPU on 2 cores, paid here instead of by the
# first insertion (or by every test worker) of a fresh checkout; later processes load them in ~0.5 s
"$VENV/bin/python" -c "from peghole.control.kernels import warm_up; warm_up()"
echo "[setup] done: $VENV $DEV"
