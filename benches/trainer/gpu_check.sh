#!/usr/bin/env bash
# Prepared CUDA check (not yet run on a GPU): builds mcrl-trainer against a CUDA libtorch 2.11
# with TCH_FORCE_CUDA=1, trains a few steps of the paper's full Swin-T at batch 64 on cuda:0,
# and reports samples/s and peak GPU memory (nvidia-smi), plus the PyTorch baseline when
# torch+torchvision import. Usage: bash benches/trainer/gpu_check.sh [steps]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
STEPS="${1:-20}"
if [[ -z "${LIBTORCH:-}" ]]; then
  if py_torch="$(python3 -c 'import os, torch; print(os.path.dirname(torch.__file__))' 2>/dev/null)"; then
    export LIBTORCH="$py_torch"
  else
    export LIBTORCH="$(bash scripts/libtorch.sh | tail -n1 | cut -d= -f2)"
  fi
fi
export LD_LIBRARY_PATH="$LIBTORCH/lib:${LD_LIBRARY_PATH:-}"
export TCH_FORCE_CUDA=1
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target/cuda}"
cargo build --release -p mcrl -p mcrl-trainer --features mcrl/torch --example throughput
bin="$CARGO_TARGET_DIR/release/examples/throughput"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
peak=0
( while sleep 0.5; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits | head -n1; done ) > /tmp/mcrl-gpu-mem.txt &
mon=$!
"$bin" --preset swin-t --batch 64 --steps "$STEPS" --warmup 3 --device cuda:0 --threads 8
kill "$mon" 2>/dev/null || true
peak="$(sort -n /tmp/mcrl-gpu-mem.txt | tail -n1)"
echo "{\"peak_gpu_memory_mib\": ${peak:-null}}"
if python3 -c 'import torch, torchvision' 2>/dev/null; then
  python3 benches/trainer/torch_baseline.py --preset swin-t --batch 64 --steps "$STEPS" --device cuda --threads 8
fi
