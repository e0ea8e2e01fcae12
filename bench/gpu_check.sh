#!/usr/bin/env bash
# On a machine with a CUDA GPU: frames/s per GPU of the embed job (default-size random-weight
# OWL-ViT B/32 + CLIP B/32, default settings: top-k 32, k-crop 8, dtype auto = bf16, batch 64),
# on the local engine and on Ray (one actor per GPU), and the GPU's rows against the CPU engine's
# within fp tolerance. SPEED ONLY: the weights are random. Writes bench/out/gpu_check.json.
#
#     bash bench/gpu_check.sh [--frames 512] [--check-frames 16]
#
# Untested where it was written (no GPU there); it needs torch with CUDA in .venv (`make install`
# installs the CPU wheel: on a GPU machine install a CUDA torch build first).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || echo "nvidia-smi: not found"
exec "$PY" bench/gpu_check.py "$@"
