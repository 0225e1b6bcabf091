#!/usr/bin/env bash
# Main job: set up, then train Stream AC(λ) on HalfCheetah-v4 (TensorBoard logs in runs/, progress bar,
# evaluation and checkpoints in models/). Extra arguments go to `sb3-stream train` (see --help).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
exec python -m sb3_stream train --algo stream_ac --env HalfCheetah-v4 --tensorboard-log runs "$@"
