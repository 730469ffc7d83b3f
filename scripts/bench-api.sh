#!/usr/bin/env bash
# API benchmarks (called by scripts/bench.sh): exact top-50 search against FAISS IndexFlatIP on
# the same data (single queries at 1 and BENCH_THREADS threads per query, batches at
# BENCH_THREADS), HNSW recall@10 and speed-up over exact, and HTTP latency of
# /v1/search/scenes at fixed offered loads (open loop, BENCH_HTTP_RATES requests/s) and its
# saturation throughput, exact and HNSW. Sizes: BENCH_SEARCH_N (default 100000,1000000),
# BENCH_HNSW_N (default 100000; the 1M index takes about 8 min to build on 2 cores),
# BENCH_HTTP_N (default 100000,1000000; the server builds an HNSW index per embedding space,
# two at 1M take about 16 min on 2 cores), BENCH_HTTP_INDEX (default exact,hnsw).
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
BIN="${CARGO_TARGET_DIR:-$ROOT/target}/release/examples"
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg) on $(nproc) cores"

echo "== search: exact top-50 vs FAISS IndexFlatIP ($THREADS threads)"
"$BIN"/search_bench --n "${BENCH_SEARCH_N:-100000,1000000}" --threads "$THREADS" \
  --per-query-threads "1,$THREADS" --hnsw-n 0 | tee "$OUT/search.txt"

echo "== search: HNSW recall@10 and latency vs exact (clustered vectors)"
"$BIN"/search_bench --n "${BENCH_HNSW_N:-100000}" --threads "$THREADS" --no-faiss \
  --hnsw-n "${BENCH_HNSW_N:-100000}" | tee "$OUT/hnsw.txt"

echo "== HTTP: POST /v1/search/scenes by id: p50/p99 at fixed offered loads (open loop), then saturation"
: > "$OUT/http.txt"
IFS=, read -r -a http_sizes <<< "${BENCH_HTTP_N:-100000,1000000}"
IFS=, read -r -a http_indexes <<< "${BENCH_HTTP_INDEX:-exact,hnsw}"
for n in "${http_sizes[@]}"; do
  for index in "${http_indexes[@]}"; do
    "$BIN"/http_bench --n "$n" --index "$index" --rates "${BENCH_HTTP_RATES:-50,100,200}" \
      --rate-secs 10 --open-conns 16 --conns 8 --secs 10 | tee -a "$OUT/http.txt"
  done
done
