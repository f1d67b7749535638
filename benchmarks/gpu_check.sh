#!/usr/bin/env bash
# GPU check, for a GPU machine, from the repository root, in under 8 minutes: install what is missing, compare every
# algorithm's losses and one gradient step on the GPU with the CPU, then time gradient steps/s on the GPU
# (fp32 and bf16, eager; compiled steps checked against eager for every compilable algorithm, timed for IHIQL and
# GCMBC). Writes gpu_check.json into $OUT (or the current directory) and prints it.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=egl
python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 2)" \
    || { echo "gpu check: needs a CUDA torch and a GPU" >&2; exit 2; }
python -c "import mango_learn" 2>/dev/null || python -m pip install --quiet --no-deps -e .
python -c "import zarr, numcodecs, h5py, click, fsspec, gymnasium" 2>/dev/null \
    || python -m pip install --quiet "zarr>=3" numcodecs h5py click fsspec gymnasium mujoco ogbench mcap pillow
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
timeout 450 python benchmarks/gpu_check.py --out "${OUT:-.}/gpu_check.json" "$@"
