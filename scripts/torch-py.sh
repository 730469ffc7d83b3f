#!/usr/bin/env bash
# Installs PyPI's torch==2.11.0 and torchvision==0.26.0 into .cache/torch-py-2.11, idempotently,
# for the parity fixtures (tests/parity/make_golden.py), the export check
# (tests/parity/check_export.py) and the trainer benchmark's PyTorch baseline. The packages are
# pinned in tests/parity/requirements.txt and installed without dependency resolution, which
# leaves out triton and the CUDA libraries that only GPU work loads (3.5 GB on disk instead of
# 4.7 GB), and without pip's cache, which would keep a second copy of every wheel. Used as
#
#   PYTHONPATH=.cache/torch-py-2.11 .venv/bin/python ...
#
# (the venv supplies numpy, Pillow and pyarrow). Prints the folder.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${MCRL_PYTHON:-$ROOT/.venv/bin/python}"
DEST="$ROOT/.cache/torch-py-2.11"
STAMP="$DEST/.installed-torch-2.11.0-torchvision-0.26.0-no-cuda-deps"
if [[ -f "$STAMP" ]] && PYTHONPATH="$DEST" "$PY" -c 'import torch, torchvision' 2>/dev/null; then
  echo "$DEST"
  exit 0
fi
echo "installing torch==2.11.0 and torchvision==0.26.0 into $DEST (about 3.5 GB, once)" >&2
# An install from before the pins carries 1.2 GB that is never loaded: start over.
rm -rf "$DEST"
mkdir -p "$ROOT/.cache/wheels"
"$PY" -m pip install -q --disable-pip-version-check --no-cache-dir --no-deps --target "$DEST" \
  --find-links "$ROOT/.cache/wheels" -r "$ROOT/tests/parity/requirements.txt" >&2
PYTHONPATH="$DEST" "$PY" -c 'import torch, torchvision; assert torch.__version__.startswith("2.11.0") and torchvision.__version__.startswith("0.26.0"), (torch.__version__, torchvision.__version__)'
touch "$STAMP"
echo "$DEST"
