#!/usr/bin/env bash
# Set up, then run the whole test suite (learning tests included) on all cores.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
exec python -m pytest -q -n "${PYTEST_WORKERS:-2}" --durations=15 "$@"
