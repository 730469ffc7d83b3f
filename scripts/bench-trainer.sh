#!/usr/bin/env bash
# Trainer benchmark (called by scripts/bench.sh): training-step samples/s of our tch model
# against the same model in PyTorch (benches/trainer/torch_baseline.py), same preset, batch and
# threads, alternating runs on this machine; and the loader alone against the step.
# Needs a full PyTorch for the baseline: installed once into .cache/bench-py (several GB).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${BENCH_OUT:-$ROOT/bench-out}"
PRESET="${BENCH_PRESET:-swin-micro}"
BATCH="${BENCH_BATCH:-16}"
STEPS="${BENCH_STEPS:-10}"
THREADS="${BENCH_THREADS:-$(nproc)}"
PYDIR="$ROOT/.cache/bench-py"
mkdir -p "$OUT"
cd "$ROOT"
if [ ! -f "$PYDIR/.installed" ]; then
  python3 -m pip install -q --disable-pip-version-check --target "$PYDIR" torch==2.11.0
  python3 -m pip install -q --disable-pip-version-check --no-deps --target "$PYDIR" torchvision==0.26.0
  touch "$PYDIR/.installed"
fi
cargo build --release -q -p mcrl-trainer --example throughput
ours() { target/release/examples/throughput --preset "$PRESET" --sensor cnn1d --batch "$BATCH" --steps "$STEPS" --threads "$THREADS" "$@"; }
theirs() { PYTHONPATH="$PYDIR" python3 benches/trainer/torch_baseline.py --preset "$PRESET" --batch "$BATCH" --steps "$STEPS" --threads "$THREADS"; }

echo "== trainer: $PRESET, batch $BATCH, $THREADS threads, train step samples/s (two alternating runs each)"
: > "$OUT/trainer.jsonl"
for round in 1 2; do
  ours | tail -n1 | sed 's/^{/{"impl":"mcrl",/' | tee -a "$OUT/trainer.jsonl"
  theirs | tail -n1 | sed 's/^{/{"impl":"pytorch",/' | tee -a "$OUT/trainer.jsonl"
done
python3 - "$OUT/trainer.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
def best(impl):
    return max(r["step_samples_per_s"] for r in rows if r["impl"] == impl)
ours, theirs = best("mcrl"), best("pytorch")
print(f"best of two: mcrl {ours:.2f} samples/s, PyTorch {theirs:.2f} samples/s: {ours / theirs:.2f}x")
PY

echo "== trainer: loader alone (Parquet, shuffle, JPEG decode, batching) vs the step"
rm -rf "$OUT/loader-store"
ours --make-store "$OUT/loader-store" --logs 8 --per-log 64 | tee "$OUT/loader.json"
