#!/usr/bin/env bash
# Set up inseg-log on a fresh Debian/Ubuntu machine with Python 3.11:
#   system library for open3d (libusb-1.0-0), a virtual environment in .venv, the package.
# Usage: bash scripts/setup.sh [--test]     (--test also installs the test tools and Ray)
set -euo pipefail
cd "$(dirname "$0")/.."

extras=""
[[ "${1:-}" == "--test" ]] && extras="[test,ray]"

if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
  echo "setup: installing libusb-1.0-0 (needed by open3d)" >&2
  SUDO=""
  [[ "$(id -u)" != "0" ]] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

PYTHON="${PYTHON:-python3.11}"
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
"$PYTHON" -c 'import sys; assert sys.version_info >= (3, 11), "inseg-log needs Python >= 3.11"'

[[ -x .venv/bin/python ]] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# The recorder/replayer/schemas folders install as inseg_log.* subpackages, so setuptools maps
# the editable install with an import hook and prints an "Editable installation" notice about it
# (information only, nothing to act on): hidden.
PYTHONWARNINGS="ignore:Editable installation" \
  .venv/bin/python -m pip install -q -c constraints.txt -e ".${extras}"
# Compile the numba kernels now (into numba's cache: __pycache__ next to the sources, or
# $NUMBA_CACHE_DIR), so the first frame of the first run does not wait 10-20 s for them.
echo "setup: compiling the numba kernels (once; 15-60 s)" >&2
.venv/bin/python -m inseg_log.warmup
echo "setup: ready (.venv/bin/inseg-log)" >&2
