#!/usr/bin/env python3
"""FAISS IndexFlatIP baseline for `search_bench` (mcrl-api): exact top-k inner-product search over
the same raw little-endian f32 files the Rust bench writes, with the same thread count.

Prints one JSON line: {"faiss": version, "n", "single_ms" (per query, one at a time, at
--threads), "single_ms_t<T>" (the same at T OpenMP threads, for each T of --single-threads),
"batch_ms" (per batch), "batch_query_ms", "top_ids" (ids of query 0, to check agreement)}.

FAISS's flat index parallelises over queries: one query runs on one thread whatever the thread
count, so "single_ms_t2" measures what two threads allowed give one query, not two threads at work.

    pip install faiss-cpu numpy
    python3 benches/api/faiss_baseline.py --base base.f32 --queries q.f32 --dim 128 --k 50 \
        --threads 2 --single-threads 1,2 --single 100 --batch 64 --reps 5
"""
import argparse
import json
import time

import faiss
import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", required=True)
    ap.add_argument("--queries", required=True)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--k", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--single-threads", default="", help="comma-separated thread counts for single queries")
    ap.add_argument("--single", type=int, default=100, help="queries timed one at a time")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--reps", type=int, default=5, help="batches timed")
    a = ap.parse_args()

    faiss.omp_set_num_threads(a.threads)
    xb = np.fromfile(a.base, dtype="<f4").reshape(-1, a.dim)
    xq = np.fromfile(a.queries, dtype="<f4").reshape(-1, a.dim)
    index = faiss.IndexFlatIP(a.dim)
    index.add(xb)

    # Warm-up (page in the data, spin up the thread pool).
    index.search(xq[:1], a.k)
    index.search(xq[: a.batch], a.k)

    def single_ms(threads):
        faiss.omp_set_num_threads(threads)
        index.search(xq[:1], a.k)
        t0 = time.perf_counter()
        for i in range(a.single):
            index.search(xq[i : i + 1], a.k)
        return (time.perf_counter() - t0) * 1e3 / a.single

    per_thread = {f"single_ms_t{t}": single_ms(int(t)) for t in a.single_threads.split(",") if t}
    single = single_ms(a.threads)

    t0 = time.perf_counter()
    for r in range(a.reps):
        off = (r * a.batch) % max(1, len(xq) - a.batch + 1)
        index.search(xq[off : off + a.batch], a.k)
    batch_ms = (time.perf_counter() - t0) * 1e3 / a.reps

    _, ids = index.search(xq[:1], a.k)
    print(
        json.dumps(
            {
                "faiss": faiss.__version__,
                "n": int(xb.shape[0]),
                "threads": a.threads,
                "single_ms": single,
                **per_thread,
                "batch_ms": batch_ms,
                "batch_query_ms": batch_ms / a.batch,
                "top_ids": [int(x) for x in ids[0]],
            }
        )
    )


if __name__ == "__main__":
    main()
