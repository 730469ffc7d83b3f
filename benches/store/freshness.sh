#!/usr/bin/env bash
# Freshness benchmark: how long a new drive log takes from landing in a watched folder to being
# answered by /v1/search/scenes (ingest + embed + server reload), and where the time goes.
#
# A store of BENCH_FRESH_LOGS synthetic logs (60 s each) is ingested, a model is trained on it
# (BENCH_FRESH_VISION, default swin-micro; one epoch of BENCH_FRESH_STEPS steps: the timing
# does not depend on how well it learned) and embedded; `mcrl serve --reload-s 1` and
# `mcrl ingest --watch --embed-with` run on it; then a new 120 s log is dropped into the
# watched folder (written beside, renamed in) and /v1/search/scenes is polled by its first
# triplet id (read from /v1/sql as soon as its triplets land) every 50 ms until it answers 200.
#
# Baseline, measured in the same run on the same store: `mcrl embed --all`, what the embed step
# cost when every embed rewrote the whole table. The ratio printed is the watcher's per-log
# embed step (from the log landing to its embeddings being published) over that baseline: the
# per-log step costs the new log only, the baseline grows with the store.
#
# Needs a build with libtorch: `cargo build --release --features torch` (LIBTORCH set); MCRL_BIN
# picks another binary (e.g. target/debug/mcrl).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
MCRL="${MCRL_BIN:-$ROOT/target/release/mcrl}"
LOGS="${BENCH_FRESH_LOGS:-8}"
VISION="${BENCH_FRESH_VISION:-swin-micro}"
STEPS="${BENCH_FRESH_STEPS:-4}"
OUT="${BENCH_OUT:-$ROOT/bench-out}"
mkdir -p "$OUT"
[ -x "$MCRL" ] || { echo "no $MCRL: run cargo build --release --features torch" >&2; exit 1; }

WORK="$(mktemp -d)"
PIDS=()
cleanup() {
  for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  rm -rf "$WORK"
}
trap cleanup EXIT
now() { date +%s.%N; }
secs() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.2f", b - a }'; }

echo "== setup: $LOGS logs of 60 s, model $VISION ($STEPS steps), in $WORK"
"$MCRL" synth --out "$WORK/logs" --logs "$LOGS" --seconds 60 --seed 11 >/dev/null
"$MCRL" ingest "$WORK/logs" --store "$WORK/store" --quiet 2>/dev/null
"$MCRL" train --store "$WORK/store" --model-id fresh --device cpu --vision "$VISION" \
  --epochs 1 --max-steps "$STEPS" --batch-size 16 --splits train,test \
  --no-embed --quiet >/dev/null
t=$(now)
"$MCRL" embed --store "$WORK/store" --model-id fresh --device cpu --all >/dev/null 2>&1
baseline=$(secs "$t" "$(now)")
triplets=$("$MCRL" sql "SELECT count(*) FROM triplets" --store "$WORK/store" --format csv | tail -1)
echo "baseline: embed --all of $triplets triplets in $LOGS logs: ${baseline} s"

"$MCRL" synth --out "$WORK/new" --logs 1 --seconds 120 --seed 12 >/dev/null
NEW="$(ls "$WORK/new"/*.mcap)"
ID="$(basename "$NEW" .mcap)"
mkdir -p "$WORK/incoming"
PORT=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
"$MCRL" serve --store "$WORK/store" --addr "127.0.0.1:$PORT" --reload-s 1 2>/dev/null &
PIDS+=($!)
"$MCRL" ingest --watch "$WORK/incoming" --store "$WORK/store" --embed-with fresh \
  --embed-device cpu --poll-s 1 --json >"$WORK/events.jsonl" 2>"$WORK/watch.log" &
PIDS+=($!)
until curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null; do sleep 0.1; done
until grep -q '"caught_up"' "$WORK/events.jsonl" 2>/dev/null; do sleep 0.1; done

cp "$NEW" "$WORK/incoming/.$ID.part"
t0=$(now)
mv "$WORK/incoming/.$ID.part" "$WORK/incoming/$ID.mcap"
# The log's first triplet id, from /v1/sql once its triplets are in the store.
first_triplet() {
  curl -s -H 'content-type: application/json' "http://127.0.0.1:$PORT/v1/sql" \
    -d "{\"query\": \"SELECT triplet_id FROM triplets WHERE log = '$ID' ORDER BY window_index LIMIT 1\"}" \
    | jq -r '.rows[0].triplet_id // empty' 2>/dev/null || true
}
TRIPLET=""
while :; do
  [ -n "$TRIPLET" ] || TRIPLET="$(first_triplet)"
  if [ -n "$TRIPLET" ] && [ "$(curl -s -o /dev/null -w '%{http_code}' -H 'content-type: application/json' \
    -d "{\"triplet_id\": \"$TRIPLET\", \"k\": 5}" "http://127.0.0.1:$PORT/v1/search/scenes")" = 200 ]; then
    break
  fi
  sleep 0.05
done
answered=$(now)
total=$(secs "$t0" "$answered")
# The events of the round are written once its embed process has exited.
until grep -q '"event":"embedded"' "$WORK/events.jsonl"; do sleep 0.1; done

ingesting=$(grep '"event":"ingesting"' "$WORK/events.jsonl" | tail -1)
ingested=$(grep '"event":"ingested"' "$WORK/events.jsonl" | tail -1)
embedded=$(grep '"event":"embedded"' "$WORK/events.jsonl" | tail -1)
t_ingesting=$(jq -r '.t' <<<"$ingesting")
t_ingested=$(jq -r '.t' <<<"$ingested")
t_published=$(jq -r '.published_t' <<<"$embedded")
embed_all=$(jq -r '.seconds' <<<"$embedded")
embed_inner=$(jq -r '.embed_seconds' <<<"$embedded")
{
  echo "== freshness of one new 120 s log ($ID, $(jq -r '.triplets' <<<"$ingested") triplets), $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"
  echo "drop → /v1/search/scenes 200 by $TRIPLET: ${total} s"
  echo "  detected by the watcher (poll 1 s):      $(secs "$t0" "$t_ingesting") s"
  echo "  ingest (read, sync, JPEG, publish):      $(secs "$t_ingesting" "$t_ingested") s"
  echo "  embed process until the log is published: $(secs "$t_ingested" "$t_published") s"
  echo "    of which embed_with (model load + run): ${embed_inner} s"
  echo "  server reload (poll 1 s) until answered: $(secs "$t_published" "$answered") s"
  echo "  (the embed process took ${embed_all} s in all, exit included)"
  echo "baseline embed --all (store of $LOGS logs): ${baseline} s"
  embed_step=$(secs "$t_ingested" "$t_published")
  awk -v e="$embed_step" -v b="$baseline" 'BEGIN { printf "ratio per-log embed step / full re-embed: %.2f\n", e / b }'
} | tee "$OUT/freshness.txt"
