#!/usr/bin/env bash
# Installs libtorch (from PyPI's torch==2.11.0 wheel, no Python deps) into .cache/libtorch-2.11,
# idempotently, and prints the LIBTORCH=... line to export. tch 0.24.0 expects libtorch 2.11.
#
#   eval "$(bash scripts/libtorch.sh | tail -n1)"; export LD_LIBRARY_PATH=$LIBTORCH/lib
#
# The nvidia-cuda-runtime / nvidia-cuda-cupti versions are read from the wheel's own METADATA
# (Requires-Dist), so the CUDA runtime matches the one torch 2.11.0 was built against.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TORCH_VERSION="${TORCH_VERSION:-2.11.0}"
CACHE="$ROOT/.cache"
DEST="$CACHE/libtorch-2.11"
WHEELS="$CACHE/wheels"
STAMP="$DEST/.installed-$TORCH_VERSION"

if [[ -f "$STAMP" && -f "$DEST/torch/lib/libtorch_cpu.so" ]]; then
  echo "LIBTORCH=$DEST/torch"
  exit 0
fi

mkdir -p "$WHEELS"
wheel="$(ls "$WHEELS"/torch-"$TORCH_VERSION"-*.whl 2>/dev/null | head -n1 || true)"
if [[ -z "$wheel" ]]; then
  echo "downloading torch==$TORCH_VERSION (large, once) into $WHEELS" >&2
  python3 -m pip download --no-cache-dir --no-deps --dest "$WHEELS" "torch==$TORCH_VERSION" >&2
  wheel="$(ls "$WHEELS"/torch-"$TORCH_VERSION"-*.whl | head -n1)"
fi

# torch 2.11.0 names its CUDA runtime through the `cuda-toolkit[cudart,cupti,...]==X` meta-package,
# whose extras pin nvidia-cuda-runtime / nvidia-cuda-cupti; older wheels name them directly.
read_pins() { # wheel -> "name==version" lines for nvidia-cuda-runtime, nvidia-cuda-cupti, cuda-toolkit
  python3 - "$1" <<'PY2'
import re, sys, zipfile
z = zipfile.ZipFile(sys.argv[1])
meta = z.read(next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))).decode()
seen = set()
for line in meta.splitlines():
    m = re.match(r"Requires-Dist:\s*([A-Za-z0-9_.-]+)(\[[^\]]*\])?\s*==\s*([^;\s]+)", line)
    if not m:
        continue
    name = m.group(1).lower().replace("_", "-")
    if name in ("nvidia-cuda-runtime", "nvidia-cuda-cupti", "cuda-toolkit") and name not in seen:
        seen.add(name)
        print(f"{name}=={m.group(3)}")
PY2
}
pins="$(read_pins "$wheel")"
toolkit="$(grep '^cuda-toolkit==' <<<"$pins" || true)"
if [[ -n "$toolkit" ]]; then
  tk_wheel="$(ls "$WHEELS"/cuda_toolkit-"${toolkit#cuda-toolkit==}"-*.whl 2>/dev/null | head -n1 || true)"
  if [[ -z "$tk_wheel" ]]; then
    python3 -m pip download --no-cache-dir --no-deps --dest "$WHEELS" "$toolkit" >&2
    tk_wheel="$(ls "$WHEELS"/cuda_toolkit-"${toolkit#cuda-toolkit==}"-*.whl | head -n1)"
  fi
  pins="$pins"$'\n'"$(read_pins "$tk_wheel")"
fi
extra=()
for pkg in nvidia-cuda-runtime nvidia-cuda-cupti; do
  spec="$(grep "^$pkg==" <<<"$pins" | head -n1 || true)"
  if [[ -n "$spec" ]]; then extra+=("$spec"); fi
done
echo "installing $wheel ${extra[*]:-} into $DEST" >&2

rm -rf "$DEST"
python3 -m pip install --no-cache-dir --no-deps --no-compile --target "$DEST" "$wheel" "${extra[@]}" >&2
touch "$STAMP"
echo "LIBTORCH=$DEST/torch"
