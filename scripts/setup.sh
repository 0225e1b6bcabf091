#!/usr/bin/env bash
# Creates .venv (if needed) and installs sb3-stream with every extra the tests and the main job use.
# torch is pinned to the CPU build that this environment provides; the package itself accepts torch>=2.1.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -m pip install --quiet "torch==2.13.0"
python -m pip install --quiet -e ".[all]"
