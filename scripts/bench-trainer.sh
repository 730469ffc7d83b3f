#!/usr/bin/env bash
# Trainer benchmark (called by scripts/bench.sh): training-step samples/s of our tch model
# against the same network in PyTorch 2.11 (benches/trainer/torch_baseline.py, built from the
# modules the parity tests check), for both architectures, same preset, batch and threads,
# in runs of alternating order on this machine, each side with glibc's malloc defaults and with
# freed memory kept (what mcrl-train does); the load average is printed with every run because the
# machine may be shared. Then the loader alone against the step.
# Needs the full PyTorch wheel: installed once into .cache/torch-py-2.11 (scripts/torch-py.sh).
#
#   BENCH_PRESET=swin-micro BENCH_BATCH=16 BENCH_STEPS=20 BENCH_ROUNDS=3 bash scripts/bench-trainer.sh
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${BENCH_OUT:-$ROOT/bench-out}"
PRESET="${BENCH_PRESET:-swin-micro}"
BATCH="${BENCH_BATCH:-16}"
STEPS="${BENCH_STEPS:-20}"
ROUNDS="${BENCH_ROUNDS:-3}"
ARCHS="${BENCH_ARCHS:-paper reference}"
THREADS="${BENCH_THREADS:-$(nproc)}"
PY="${MCRL_PYTHON:-$ROOT/.venv/bin/python}"
mkdir -p "$OUT"
cd "$ROOT"
TORCH_PY="$(bash scripts/torch-py.sh)"
# With the root package selected too, features unify as in `make build` (no second release build).
cargo build --release -q -p mcrl -p mcrl-trainer --features mcrl/torch --example throughput
load() { cut -d' ' -f1-3 /proc/loadavg; }
ours() { target/release/examples/throughput --arch "$1" --preset "$PRESET" --batch "$BATCH" --steps "$STEPS" --threads "$THREADS" "${@:2}"; }
theirs() { PYTHONPATH="$TORCH_PY" "$PY" benches/trainer/torch_baseline.py --arch "$1" --preset "$PRESET" --batch "$BATCH" --steps "$STEPS" --threads "$THREADS"; }
# mcrl-train keeps freed tensor memory in the process (trainer/src/memory.rs: glibc's mmap and
# trim thresholds). Both sides are measured with and without it, so the ratio shows what the
# setting is worth apart from the kernels (which are libtorch's on both sides).
theirs_kept() { MALLOC_MMAP_THRESHOLD_=1073741824 MALLOC_TRIM_THRESHOLD_=2147483647 theirs "$1" | sed 's/"impl": "pytorch"/"impl": "pytorch-kept-memory"/'; }
# One JSON line per run, with the load average (1, 5, 15 min) just before it.
tag() { "$PY" -c 'import json, sys; r = json.loads(sys.stdin.read().strip().splitlines()[-1]); r["loadavg_before"] = sys.argv[1]; print(json.dumps(r))' "$1"; }
run() { local l; l="$(load)"; "$@" | tag "$l" | tee -a "$OUT/trainer.jsonl"; }

echo "== trainer: $PRESET, batch $BATCH, $THREADS threads, train step samples/s ($ROUNDS rounds per arch, order alternating)"
: > "$OUT/trainer.jsonl"
for round in $(seq "$ROUNDS"); do
  for arch in $ARCHS; do
    if [ $((round % 2)) = 1 ]; then
      run ours "$arch"; run theirs "$arch"; run ours "$arch" --glibc-defaults; run theirs_kept "$arch"
    else
      run theirs_kept "$arch"; run ours "$arch" --glibc-defaults; run theirs "$arch"; run ours "$arch"
    fi
  done
done
"$PY" - "$OUT/trainer.jsonl" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
impls = ("mcrl", "pytorch", "mcrl-glibc-defaults", "pytorch-kept-memory")
for arch in dict.fromkeys(r["arch"] for r in rows):
    sps = {impl: [r["step_samples_per_s"] for r in rows if r["arch"] == arch and r["impl"] == impl]
           for impl in impls}
    missing = {k: len(v) for k, v in sps.items() if not v}
    if missing:
        sys.exit(f"arch {arch}: missing runs of {sorted(missing)}")
    med = {k: statistics.median(v) for k, v in sps.items()}
    loads = [r["loadavg_before"].split()[0] for r in rows if r["arch"] == arch]
    print(f"{arch}: mcrl {', '.join(f'{x:.2f}' for x in sps['mcrl'])} samples/s; "
          f"PyTorch {', '.join(f'{x:.2f}' for x in sps['pytorch'])}; "
          f"median ratio {med['mcrl'] / med['pytorch']:.2f}x "
          f"(1-min load before the runs: {', '.join(loads)})")
    print(f"  same allocator on both sides: glibc defaults {med['mcrl-glibc-defaults'] / med['pytorch']:.2f}x "
          f"({med['mcrl-glibc-defaults']:.2f} vs {med['pytorch']:.2f}); freed memory kept "
          f"{med['mcrl'] / med['pytorch-kept-memory']:.2f}x ({med['mcrl']:.2f} vs {med['pytorch-kept-memory']:.2f})")
    for impl in impls:
        ph = [r["phase_ms"] for r in rows if r["arch"] == arch and r["impl"] == impl]
        print(f"  {impl:20} median ms per step: " + ", ".join(
            f"{k} {statistics.median(p[k] for p in ph):.1f}" for k in ("forward", "backward", "optimizer")))
PY

echo "== trainer: loader alone (Parquet, shuffle, JPEG decode, batching) vs the step"
rm -rf "$OUT/loader-store"
ours paper --make-store "$OUT/loader-store" --logs 8 --per-log 64 | tee "$OUT/loader.json"
