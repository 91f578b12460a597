#!/usr/bin/env bash
# Set up ravla on a fresh machine: system libraries for MuJoCo's offscreen rendering on CPU, a
# virtualenv in .venv, ravla-client, ravla and its plugins installed editable. `--test` adds the
# test tools and the LIBERO plugin (whose tests run in CI). Safe to run again: it only installs
# what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
want_tests=0
[ "${1:-}" = "--test" ] && want_tests=1

# EGL (llvmpipe) or OSMesa for rendering without a display or GPU
if ! ldconfig -p | grep -q libEGL.so.1 || ! ldconfig -p | grep -q libOSMesa.so; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libegl1 libosmesa6 libgl1 >/dev/null
fi
# the rollout viewer's tests drive Debian's Chromium headless (tests/evaluate/test_viewer.py)
if [ "$want_tests" = 1 ] && { ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; }; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium chromium-driver >/dev/null
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
# torch is pinned to the CPU build (an unpinned torch pulls a multi-GB CUDA build)
python -m pip install -q "torch==2.13.0"
# ravla depends on ravla-client, which is not on PyPI: install it from the checkout first, so that
# pip never looks for it on an index
python -m pip install -q -e packages/ravla-client
if [ "$want_tests" = 1 ]; then
  python -m pip install -q -e ".[test]" -e "plugins/ravla-ur5e[rtde]"
else
  python -m pip install -q -e . -e "plugins/ravla-ur5e[rtde]"
fi
if [ "$want_tests" = 1 ] && [ -f plugins/ravla-libero/install.sh ]; then
  bash plugins/ravla-libero/install.sh
fi
python -c "import ravla, torch; print('ravla', ravla.__version__, 'torch', torch.__version__)"
