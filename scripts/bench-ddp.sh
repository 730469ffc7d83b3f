#!/usr/bin/env bash
# Data-parallel benchmark (called by scripts/bench.sh; docs/distributed.md): training-step
# samples/s on random inputs (trainer/examples/throughput.rs, the step `mcrl train` takes) of
#   - 2 single-thread ranks launched by PyTorch's torchrun (c10d, Gloo, loopback) against
#     1 single-thread process at the same global batch (goal ≥ 1.8x on 2 cores), and
#   - the same 2 ranks against PyTorch DDP (benches/trainer/torch_baseline.py under torchrun:
#     the same network, Gloo, batch and threads; goal ≥ 1.0x),
# with local negatives (what DDP does) and global ones (both sides all-gather), in rounds of
# alternating order, medians reported. Needs the full PyTorch wheel (scripts/torch-py.sh).
#
#   BENCH_PRESET=swin-micro BENCH_BATCH=8 BENCH_STEPS=20 BENCH_ROUNDS=3 bash scripts/bench-ddp.sh
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${BENCH_OUT:-$ROOT/bench-out}"
PRESET="${BENCH_PRESET:-swin-micro}"
BATCH="${BENCH_BATCH:-8}"          # per rank; the single process takes 2x
STEPS="${BENCH_STEPS:-20}"
ROUNDS="${BENCH_ROUNDS:-3}"
PY="${MCRL_PYTHON:-$ROOT/.venv/bin/python}"
mkdir -p "$OUT"
cd "$ROOT"
TORCH_PY="$(bash scripts/torch-py.sh)"
cargo build --release -q -p mcrl -p mcrl-trainer --features mcrl/torch --example throughput
BIN="${CARGO_TARGET_DIR:-$ROOT/target}/release/examples/throughput"
export OMP_NUM_THREADS=1
common=(--arch paper --preset "$PRESET" --steps "$STEPS" --threads 1)
port() { "$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
torchrun() { PYTHONPATH="$TORCH_PY" "$PY" -m torch.distributed.run --nnodes 1 --nproc-per-node 2 \
  --master-addr 127.0.0.1 --master-port "$(port)" "$@"; }
tag() { "$PY" -c 'import json, sys; r = json.loads(sys.stdin.read().strip().splitlines()[-1]); r["case"] = sys.argv[1]; print(json.dumps(r))' "$1"; }
ours_one() { "$BIN" "${common[@]}" --batch $((2 * BATCH)) | tag ours-1; }
ours_two() { torchrun --no-python "$BIN" "${common[@]}" --batch "$BATCH" --negatives "$1" | tag "ours-2-$1"; }
ddp_two() { PYTHONPATH="$TORCH_PY" torchrun benches/trainer/torch_baseline.py "${common[@]}" --batch "$BATCH" --negatives "$1" | tag "ddp-2-$1"; }
torch_one() { PYTHONPATH="$TORCH_PY" "$PY" benches/trainer/torch_baseline.py "${common[@]}" --batch $((2 * BATCH)) | tag torch-1; }

echo "== data-parallel: $PRESET, batch $BATCH per rank, 2 ranks x 1 thread against 1 process x 1 thread (global batch $((2 * BATCH)))"
: > "$OUT/ddp.jsonl"
for round in $(seq "$ROUNDS"); do
  cases=(ours_one "ours_two local" "ddp_two local" "ours_two global" "ddp_two global" torch_one)
  if [ $((round % 2)) = 0 ]; then cases=(torch_one "ddp_two global" "ours_two global" "ddp_two local" "ours_two local" ours_one); fi
  for c in "${cases[@]}"; do $c | tee -a "$OUT/ddp.jsonl"; done
done
"$PY" - "$OUT/ddp.jsonl" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
med = {c: statistics.median(r["step_samples_per_s"] for r in rows if r["case"] == c)
       for c in dict.fromkeys(r["case"] for r in rows)}
for c, v in med.items():
    print(f"  {c:16} {v:8.2f} samples/s (median of {sum(r['case'] == c for r in rows)})")
for neg in ("local", "global"):
    print(f"{neg} negatives: mcrl 2 ranks / mcrl 1 process = {med[f'ours-2-{neg}'] / med['ours-1']:.2f}x (goal >= 1.8x); "
          f"mcrl 2 ranks / PyTorch DDP 2 ranks = {med[f'ours-2-{neg}'] / med[f'ddp-2-{neg}']:.2f}x (goal >= 1.0x)")
print(f"one process: mcrl / PyTorch = {med['ours-1'] / med['torch-1']:.2f}x")
PY
