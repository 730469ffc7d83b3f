#!/usr/bin/env bash
# `make bench`: every performance claim of the README, each as a ratio against a baseline
# measured in this same run on this machine. Results go to bench-out/ (JSON) and stdout.
# BENCH_ONLY=ingest skips the API and trainer benchmarks; BENCH_ONLY=python runs only the
# comparison with the Python ingest baseline.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
MCRL="${CARGO_TARGET_DIR:-$ROOT/target}/release/mcrl"
PY="$ROOT/.venv/bin/python"
OUT="${BENCH_OUT:-$ROOT/bench-out}"
mkdir -p "$OUT"
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg) on $(nproc) cores"

peak_rss_mb() { # command... → peak RSS of the command in MB (via getrusage of the child)
  "$PY" - "$@" <<'PY'
import resource, subprocess, sys
subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
print(f"{resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.1f}")
PY
}

# Two kinds of log (TartanDrive topics and rates, 760 messages per second of log):
# message-heavy — the default 512×272 JPEG camera at 10 Hz, where decoding messages is the job;
# image-heavy — a 1024×544 JPEG camera at 30 Hz, where most bytes are images.
MSG="$OUT/logs-message-heavy"
IMG="$OUT/logs-image-heavy"
[ -d "$MSG" ] || "$MCRL" synth --out "$MSG" --logs 4 --seconds 60 --seed 21
[ -d "$IMG" ] || "$MCRL" synth --out "$IMG" --logs 1 --seconds 60 --seed 22 --width 1024 --height 544 --camera-hz 30

for kind in message-heavy image-heavy; do
  [ "${BENCH_ONLY:-}" = python ] && break
  echo "== ingest ($kind logs): throughput over the mcap-crate read floor, --jobs 1 and --jobs 2"
  # Five rounds, medians: single rounds vary by 10-20 % on a shared 2-core VM.
  "$MCRL" bench ingest "$OUT/logs-$kind" --jobs 2 --rounds 5 --json > "$OUT/ingest-$kind.json"
  "$MCRL" bench ingest "$OUT/logs-$kind" --jobs 2 --rounds 5
done

echo "== ingest: against the straightforward Python baseline (python mcap + numpy + Pillow + pyarrow), same files"
# Both pinned to one core (Python is single-threaded), in alternation for three rounds, each
# figure the median of its three: one run of either varied by up to 2x on the shared VM.
for kind in message-heavy image-heavy; do
  : > "$OUT/python-vs-mcrl-$kind.txt"
  for round in 1 2 3; do
    rm -rf "$OUT/py-ingest" "$OUT/rs-ingest"
    # Python: the script's own timing (its ingest loop, imports and interpreter start-up
    # excluded) and the whole process (from exec to exit, as mcrl is timed).
    py_start=$(date +%s.%N)
    taskset -c 0 "$PY" "$ROOT/benches/ingest/python_baseline.py" "$OUT/py-ingest" "$OUT/logs-$kind"/*.mcap > "$OUT/python-ingest-$kind.json"
    py_end=$(date +%s.%N)
    start=$(date +%s.%N)
    taskset -c 0 "$MCRL" ingest "$OUT/logs-$kind" --store "$OUT/rs-ingest" --jobs 1 -q > /dev/null 2>&1
    end=$(date +%s.%N)
    echo "$("$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["seconds"])' "$OUT/python-ingest-$kind.json") $start $end $py_start $py_end" >> "$OUT/python-vs-mcrl-$kind.txt"
  done
  ceiling_json="$OUT/ingest-$kind.json"
  [ "${BENCH_ONLY:-}" = python ] && ceiling_json=""
  "$PY" - "$OUT/python-vs-mcrl-$kind.txt" "$kind" "$ceiling_json" <<'PY'
import json, statistics, sys
rounds = [tuple(map(float, line.split())) for line in open(sys.argv[1]) if line.strip()]
py = [r[0] for r in rounds]
py_whole = [r[4] - r[3] for r in rounds]
rs = [r[2] - r[1] for r in rounds]
p, pw, r = statistics.median(py), statistics.median(py_whole), statistics.median(rs)
rounds_of = lambda xs: ', '.join(f'{x:.2f}' for x in xs)
print(f"{sys.argv[2]}: mcrl ingest --jobs 1, whole process {r:.2f} s ({rounds_of(rs)}); both on one core")
print(f"  python baseline, its ingest loop as the script times it (imports and start-up excluded) "
      f"{p:.2f} s ({rounds_of(py)}): speed-up {p / r:.1f}x (per round {', '.join(f'{a / b:.1f}' for a, b in zip(py, rs))})")
print(f"  python baseline, whole process (exec to exit, imports included) "
      f"{pw:.2f} s ({rounds_of(py_whole)}): speed-up {pw / r:.1f}x (per round {', '.join(f'{a / b:.1f}' for a, b in zip(py_whole, rs))})")
# The same ceiling as `mcrl bench ingest` prints: reading and the observations alone, from its
# --jobs 1 run above (not run with BENCH_ONLY=python).
import os
if not os.path.exists(sys.argv[3]):
    sys.exit(0)
c = json.load(open(sys.argv[3]))["one_core_ceiling"]
least = c["read_seconds"] + c["observation_seconds"]
print(f"  ceiling: mcrl's read {c['read_seconds']:.2f} s + the observations {c['observation_seconds']:.2f} s = {least:.2f} s; at most {p / least:.1f}x were the rest free")
PY
done

[ "${BENCH_ONLY:-}" = python ] && { echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"; exit 0; }
echo "== ingest: the content hash as its own pass vs computed by the decoding read (cold page cache)"
"$MCRL" bench hash "$MSG" "$IMG"

echo "== start-up: mcrl (no libtorch) against mcrl-train (links libtorch), same run"
SMALL="$OUT/small-store"
rm -rf "$SMALL"
"$MCRL" ingest "$MSG" --store "$SMALL" -q
"$PY" - "$MCRL" "$SMALL" <<'PY'
import statistics, subprocess, sys, time, os
mcrl, store = sys.argv[1], sys.argv[2]
train = mcrl + "-train"
def median_ms(cmd, n=15):
    times = []
    for _ in range(n):
        t = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        times.append((time.perf_counter() - t) * 1000)
    return statistics.median(times)
sql = ["sql", "SELECT count(*) FROM triplets", "--store", store]
v, s = median_ms([mcrl, "--version"]), median_ms([mcrl] + sql)
line = f"mcrl --version {v:.1f} ms (target < 20); mcrl sql on a 4-log store {s:.1f} ms (target < 150)"
if os.path.exists(train):
    tv, ts = median_ms([train, "--version"]), median_ms([train] + sql)
    line += f"; with libtorch linked (mcrl-train): {tv:.1f} ms and {ts:.1f} ms = {tv / v:.1f}x and {ts / s:.1f}x slower"
print(line)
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
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"

[ "${BENCH_ONLY:-}" = ingest ] && exit 0
if [ -x "$ROOT/scripts/bench-api.sh" ]; then bash "$ROOT/scripts/bench-api.sh"; fi
if [ -x "$ROOT/scripts/bench-trainer.sh" ]; then bash "$ROOT/scripts/bench-trainer.sh"; fi
if [ -x "$ROOT/scripts/bench-ddp.sh" ]; then bash "$ROOT/scripts/bench-ddp.sh"; fi
