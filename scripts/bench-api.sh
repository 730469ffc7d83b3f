#!/usr/bin/env bash
# API benchmarks (called by scripts/bench.sh): exact top-50 search against FAISS IndexFlatIP on
# the same data and thread count, HNSW recall@10 and speed-up over exact, and HTTP latency of
# /v1/search/scenes under a loopback load. Sizes: BENCH_SEARCH_N (default 100000,1000000),
# BENCH_HNSW_N (default 100000; the 1M index takes about 8 min to build on 2 cores), BENCH_HTTP_N.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${BENCH_OUT:-$ROOT/bench-out}"
THREADS="${BENCH_THREADS:-$(nproc)}"
mkdir -p "$OUT"
cd "$ROOT"
# With the root package selected too, features unify as in `make build`: no second release
# build of DataFusion and its dependencies, only the examples.
cargo build --release -q -p mcrl -p mcrl-search -p mcrl-api --features mcrl/torch --example search_bench --example http_bench
export MCRL_PYTHON="${MCRL_PYTHON:-$ROOT/.venv/bin/python}"

echo "== search: exact top-50 vs FAISS IndexFlatIP ($THREADS threads)"
target/release/examples/search_bench --n "${BENCH_SEARCH_N:-100000,1000000}" --threads "$THREADS" \
  --hnsw-n 0 | tee "$OUT/search.txt"

echo "== search: HNSW recall@10 and latency vs exact (clustered vectors)"
target/release/examples/search_bench --n "${BENCH_HNSW_N:-100000}" --threads "$THREADS" --no-faiss \
  --hnsw-n "${BENCH_HNSW_N:-100000}" | tee "$OUT/hnsw.txt"

echo "== HTTP: POST /v1/search/scenes by id, loopback keep-alive load"
target/release/examples/http_bench --n "${BENCH_HTTP_N:-100000}" --conns 8 --secs 10 | tee "$OUT/http.txt"
