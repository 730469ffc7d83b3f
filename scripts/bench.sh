#!/usr/bin/env bash
# `make bench`: every performance claim of the README, each as a ratio against a baseline
# measured in this same run on this machine. Results go to bench-out/ (JSON) and stdout.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
MCRL="$ROOT/target/release/mcrl"
PY="$ROOT/.venv/bin/python"
OUT="${BENCH_OUT:-$ROOT/bench-out}"
mkdir -p "$OUT"

peak_rss_mb() { # command... → peak RSS of the command in MB (via getrusage of the child)
  "$PY" - "$@" <<'PY'
import resource, subprocess, sys
subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
print(f"{resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.1f}")
PY
}

echo "== ingest: throughput over the mcap-crate read floor (1 core and all cores)"
LOGS="$OUT/ingest-logs"
if [ ! -d "$LOGS" ]; then
  "$MCRL" synth --out "$LOGS" --logs 4 --seconds 120 --seed 21
fi
"$MCRL" bench ingest "$LOGS" --json > "$OUT/ingest.json"
"$MCRL" bench ingest "$LOGS"

echo "== ingest: against the straightforward Python baseline (python mcap + numpy + Pillow + pyarrow), same files"
rm -rf "$OUT/py-ingest" "$OUT/rs-ingest"
# Both pinned to one core: Python is single-threaded, and mcrl's --jobs 1 still decompresses
# chunks and decodes images on its thread pool.
taskset -c 0 "$PY" "$ROOT/benches/ingest/python_baseline.py" "$OUT/py-ingest" "$LOGS"/*.mcap > "$OUT/python-ingest.json"
start=$(date +%s.%N)
taskset -c 0 "$MCRL" ingest "$LOGS" --store "$OUT/rs-ingest" --jobs 1 -q
end=$(date +%s.%N)
"$PY" - "$OUT/python-ingest.json" "$start" "$end" <<'PY'
import json, sys
py = json.load(open(sys.argv[1]))
rs = float(sys.argv[3]) - float(sys.argv[2])
print(f"python baseline: {py['seconds']:.2f} s; mcrl ingest --jobs 1: {rs:.2f} s (both on one core); speed-up {py['seconds'] / rs:.1f}x")
PY

echo "== ingest: peak RSS at three log lengths (one log each, --jobs 1)"
RSS="$OUT/rss-logs"
if [ ! -d "$RSS/short" ]; then
  "$MCRL" synth --out "$RSS/short" --logs 1 --seconds 60 --seed 5
  "$MCRL" synth --out "$RSS/long" --logs 1 --seconds 480 --seed 5
  "$MCRL" synth --out "$RSS/longer" --logs 1 --seconds 1920 --seed 5
fi
for len in short long longer; do
  rm -rf "$OUT/rss-store-$len"
  mb=$(peak_rss_mb "$MCRL" ingest "$RSS/$len" --store "$OUT/rss-store-$len" --jobs 1 -q)
  size=$(du -m "$RSS/$len" | cut -f1)
  echo "$len log (${size} MB): peak RSS ${mb} MB"
done

if [ -x "$ROOT/scripts/bench-api.sh" ]; then bash "$ROOT/scripts/bench-api.sh"; fi
if [ -x "$ROOT/scripts/bench-trainer.sh" ]; then bash "$ROOT/scripts/bench-trainer.sh"; fi
