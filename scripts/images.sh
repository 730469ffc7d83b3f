#!/usr/bin/env bash
# Builds the container images from binaries that cargo already built, without an image registry:
#
#   mcrl-base:bookworm   Debian bookworm minbase (+ curl, CA certificates), made by mmdebstrap from
#                        Debian's mirror when no image of that name exists yet
#   mcrl:cpu             docker/Dockerfile          ingest, sql, serve (train/embed/eval on CPU too)
#   mcrl:trainer         docker/Dockerfile.trainer  train, embed, eval, dynamics
#   mcrl-moto:5.2.7      docker/Dockerfile.moto     PyPI's moto[server], the S3-compatible store of
#                        docker/docker-compose.yml
#
#   bash scripts/images.sh [--bin-dir DIR] [--base IMAGE] [--sizes FILE] [--rebuild-moto]
#
# --bin-dir holds `mcrl` and `mcrl-train` (default: $CARGO_TARGET_DIR/release, else
# target/release, i.e. `make build`'s). The build context is a folder assembled here: the two
# binaries without debug info, and the libtorch libraries mcrl-train loads (what ldd resolves
# under $LIBTORCH/.., kept in the wheel's layout so torch's RPATH to ../../nvidia still works).
# --base replaces the local base (e.g. debian:bookworm-slim where a registry is reachable).
# --sizes writes "image bytes" lines. mcrl-moto is built only when missing (or with
# --rebuild-moto). Needs a running docker daemon.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN_DIR="${CARGO_TARGET_DIR:-$ROOT/target}/release"
BASE="mcrl-base:bookworm"
SIZES=""
REBUILD_MOTO=""
MOTO_VERSION="5.2.7"
while [ $# -gt 0 ]; do
  case "$1" in
    --bin-dir) BIN_DIR="$2"; shift 2 ;;
    --base) BASE="$2"; shift 2 ;;
    --sizes) SIZES="$2"; shift 2 ;;
    --rebuild-moto) REBUILD_MOTO=1; shift ;;
    *) echo "images.sh: unknown argument $1 (see the header of $0)" >&2; exit 2 ;;
  esac
done
: "${LIBTORCH:?images.sh: LIBTORCH is not set (make images sets it to .cache/libtorch-2.11/torch)}"
for bin in mcrl mcrl-train; do
  [ -x "$BIN_DIR/$bin" ] || { echo "images.sh: no $BIN_DIR/$bin: run \`make build\` first" >&2; exit 1; }
done

# The local base: Debian's own packages, so no registry is needed.
if [ "$BASE" = "mcrl-base:bookworm" ] && ! docker image inspect "$BASE" >/dev/null 2>&1; then
  echo "images.sh: making $BASE with mmdebstrap (about a minute)" >&2
  mmdebstrap --quiet --variant=minbase --include=ca-certificates,curl bookworm - | docker import - "$BASE" >/dev/null
fi

CONTEXT="$(mktemp -d "${TMPDIR:-/tmp}/mcrl-images.XXXXXX")"
trap 'rm -rf "$CONTEXT"' EXIT
# Two contexts: the mcrl images' (binaries and libraries) and moto's (wheels), so that neither
# build sends the other's files to the daemon.
MCRL_CONTEXT="$CONTEXT/mcrl"
MOTO_CONTEXT="$CONTEXT/moto"
mkdir -p "$MCRL_CONTEXT/bin" "$MCRL_CONTEXT/torch" "$MOTO_CONTEXT/wheels"
for bin in mcrl mcrl-train; do
  strip --strip-debug -o "$MCRL_CONTEXT/bin/$bin" "$BIN_DIR/$bin"
done

# The shared libraries of mcrl-train that come from the torch wheel (the system's own, libc and
# libstdc++, are the base image's).
TORCH_ROOT="$(cd "$LIBTORCH/.." && pwd)"
closure="$(LD_LIBRARY_PATH="$LIBTORCH/lib" ldd "$BIN_DIR/mcrl-train")"
if grep -q "not found" <<<"$closure"; then
  echo "images.sh: $BIN_DIR/mcrl-train needs libraries that are not installed:" >&2
  grep "not found" <<<"$closure" >&2
  exit 1
fi
while read -r lib; do
  real="$(realpath "$lib")"
  case "$real" in
    "$TORCH_ROOT"/*) ;;
    *) continue ;;
  esac
  rel="${real#"$TORCH_ROOT"/}"
  mkdir -p "$MCRL_CONTEXT/torch/$(dirname "$rel")"
  # A hard link where the context shares the wheel's filesystem: a gigabyte not copied.
  ln "$real" "$MCRL_CONTEXT/torch/$rel" 2>/dev/null || cp "$real" "$MCRL_CONTEXT/torch/$rel"
  # The name the binary asks for (a symlink in the wheel, e.g. libcudart.so.13).
  asked="$(dirname "$rel")/$(basename "$lib")"
  [ -e "$MCRL_CONTEXT/torch/$asked" ] || ln -s "$(basename "$rel")" "$MCRL_CONTEXT/torch/$asked"
done < <(awk '$2 == "=>" && $3 ~ /^\// { print $3 }' <<<"$closure")

build() { # tag dockerfile context
  local started=$SECONDS previous
  previous="$(docker image inspect -f '{{.Id}}' "$1" 2>/dev/null || true)"
  docker build --quiet --network host --build-arg "BASE=$BASE" -t "$1" -f "$ROOT/docker/$2" "$3" >/dev/null
  # The image this tag named before (each test run's binaries make a new one), unless another
  # tag or a container still uses it.
  if [ -n "$previous" ] && [ "$previous" != "$(docker image inspect -f '{{.Id}}' "$1")" ]; then
    docker image rm "$previous" >/dev/null 2>&1 || true
  fi
  echo "images.sh: built $1 from $2 in $((SECONDS - started)) s ($(docker image inspect -f '{{.Size}}' "$1" | numfmt --to=si)B)" >&2
}
# The two mcrl images share every layer but the last few (the same RUN and COPY lines), so the
# second build only writes its metadata.
build mcrl:cpu Dockerfile "$MCRL_CONTEXT"
build mcrl:trainer Dockerfile.trainer "$MCRL_CONTEXT"

# moto's wheels, fetched here by the host's pip (its index and certificates) for the base's
# Python, so the image build itself reaches no index. The image depends only on the pinned
# version and the base: built once.
if [ -n "$REBUILD_MOTO" ] || ! docker image inspect "mcrl-moto:$MOTO_VERSION" >/dev/null 2>&1; then
  PY="${MCRL_PYTHON:-python3}"
  "$PY" -m pip download --quiet --disable-pip-version-check --dest "$MOTO_CONTEXT/wheels" \
    --only-binary=:all: --python-version 3.11 --platform manylinux2014_x86_64 \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --implementation cp \
    "moto[server]==$MOTO_VERSION" >&2
  build "mcrl-moto:$MOTO_VERSION" Dockerfile.moto "$MOTO_CONTEXT"
fi

if [ -n "$SIZES" ]; then
  for image in "$BASE" mcrl:cpu mcrl:trainer "mcrl-moto:$MOTO_VERSION"; do
    echo "$image $(docker image inspect -f '{{.Size}}' "$image")"
  done >"$SIZES"
fi
