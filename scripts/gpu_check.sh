#!/usr/bin/env bash
# One command for someone lent a single H100 or H200: which SDPA kernel attention uses under bf16,
# `wajepa profile` of the paper's config at batch 1, 2 and 4 (step time, MFU, peak memory), 10 seeds
# batched vs one by one, the GPU JPEG decode of the training cache against the CPU path, and what
# activation checkpointing saves in the encoder and in the predictor.
# Installs nothing beyond the project's own install. Budget: under 8 minutes on an H100.
#
#   bash scripts/gpu_check.sh [OUT_DIR] [--tiny]     # --tiny: the CPU-sized config (the tests run this)
#
# Writes OUT_DIR/gpu_check.json and OUT_DIR/gpu_check.md (default OUT_DIR: ./gpu_check).
set -euo pipefail
out="gpu_check"
extra=()
for arg in "$@"; do
  case "$arg" in
    --tiny) extra+=(--tiny) ;;
    -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
    *) out="$arg" ;;
  esac
done
py="${PYTHON:-python}"
"$py" -c "import navsim_wajepa" 2>/dev/null || { echo "gpu_check: install the project first (pip install -e .)" >&2; exit 2; }
"$py" -m navsim_wajepa.eval.gpu_check --out "$out" ${extra[@]+"${extra[@]}"}
