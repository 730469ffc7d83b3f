#!/usr/bin/env bash
# Fetches the headers that c10d's ProcessGroupNCCL.hpp needs and the libtorch wheel lacks (NCCL,
# the CUDA runtime, CCCL, the compiler's crt/, cuBLAS, cuSPARSE, cuSOLVER), from the PyPI wheels
# of the versions torch 2.11.0+cu130 was built with, into .cache/cuda-headers (headers only,
# about 1 GB of downloads, once), and prints the line to export for a CUDA build with NCCL:
#
#   export TCH_FORCE_CUDA=1 $(bash scripts/nccl-headers.sh | tail -n1)
#   cargo build --release --features torch        # mcrl-train then offers --dist-backend nccl
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEST="$ROOT/.cache/cuda-headers"
STAMP="$DEST/.installed"
if [[ ! -f "$STAMP" ]]; then
  WHEELS="$DEST/wheels"
  mkdir -p "$WHEELS"
  for pkg in "nvidia-nccl-cu13==2.28.9" "nvidia-cuda-runtime==13.0.96" "nvidia-cuda-cccl==13.0.85" \
             "nvidia-cuda-crt==13.0.88" "nvidia-cublas==13.1.0.3" "nvidia-cusparse==12.6.3.3" \
             "nvidia-cusolver==12.0.4.66"; do
    python3 -m pip download --no-deps --quiet --dest "$WHEELS" "$pkg" >&2 \
      || python3 -m pip download --no-deps --quiet --dest "$WHEELS" "${pkg%%==*}" >&2
  done
  for whl in "$WHEELS"/*.whl; do
    python3 - "$whl" "$DEST" <<'PY'
import sys, zipfile
z = zipfile.ZipFile(sys.argv[1])
for name in z.namelist():
    if "/include/" in name:
        z.extract(name, sys.argv[2])
PY
  done
  rm -rf "$WHEELS"
  touch "$STAMP"
fi
echo "MCRL_NCCL_INCLUDE=$DEST/nvidia/cu13/include:$DEST/nvidia/cu13/include/cccl:$DEST/nvidia/nccl/include"
