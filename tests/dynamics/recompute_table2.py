#!/usr/bin/env python3
"""Recompute the three combined RMSEs of a dynamics model (SPEC section 8) from the store's
Parquet files alone: the model's predictions under dynamics/model=<id>/predictions/ and the
40 Hz frames under frames/. Uses numpy and pyarrow only, not mcrl, so that the figures of
`mcrl dynamics eval` can be checked by anyone.

Each prediction row (log_id, t0_ns, step, t_ns, pred[7] = x y z qx qy qz qw) is compared with
the frame of its log at the same t_ns: its position (pos_x/y/z) and its orientation
(quat_x/y/z/w, normalised to unit length). Quaternions are compared up to sign: the squared
error of a quaternion is min(|q' - q|^2, |q' + q|^2). A sample is one (log_id, t0_ns) with a
prediction at every step 1..H; samples are taken in (log_id, t0_ns) order.

- rmse_pooled: sqrt(mean over samples, steps and the 7 components of the squared error).
- rmse_tartandrive: sqrt(mean over samples of the final step's squared error summed over the
  7 components); TartanDrive's evaluation/eval_prob_world_model.py.
- rmse_authors: the mean over consecutive batches of 64 samples (the last one partial) of
  sqrt(mean over the batch, steps and 7 components); the MCRL4OR authors' exp.py
  (finetune_eval), averaged over batches as in their main.py.

Usage: recompute_table2.py STORE MODEL_ID [--batch 64]; prints a JSON object.
"""

import argparse
import glob
import json
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

POSE_COLUMNS = ["pos_x", "pos_y", "pos_z", "quat_x", "quat_y", "quat_z", "quat_w"]


def read_files(pattern, columns):
    files = sorted(glob.glob(pattern))
    if not files:
        sys.exit(f"no Parquet file matches {pattern}")
    # Hive partition folders (log=...) are not read as columns: log_id is a column of its own.
    return pa.concat_tables(pq.read_table(f, columns=columns, partitioning=None) for f in files)


def read_predictions(store, model_id):
    t = read_files(
        os.path.join(store, "dynamics", f"model={model_id}", "predictions", "log=*", "*.parquet"),
        ["log_id", "t0_ns", "step", "t_ns", "pred"],
    )
    pred = t.column("pred").combine_chunks()
    values = pred.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    return (
        t.column("log_id").to_pylist(),
        t.column("t0_ns").to_numpy(),
        t.column("step").to_numpy(),
        t.column("t_ns").to_numpy(),
        values.reshape(-1, 7),
    )


def read_truth(store, log_id):
    """{t_ns: pose[7]} of a log's frames, the quaternion normalised."""
    t = read_files(os.path.join(store, "frames", f"log={log_id}", "*.parquet"), ["t_ns"] + POSE_COLUMNS)
    poses = np.stack(
        [t.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in POSE_COLUMNS], axis=1
    )
    poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    return dict(zip(t.column("t_ns").to_pylist(), poses))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("store")
    ap.add_argument("model_id")
    ap.add_argument("--batch", type=int, default=64, help="the authors' evaluation batch size")
    args = ap.parse_args()

    log_ids, t0, step, t_ns, pred = read_predictions(args.store, args.model_id)
    horizon = int(step.max())
    # (log_id, t0_ns) -> {step: row}
    samples = {}
    for i, key in enumerate(zip(log_ids, t0.tolist())):
        samples.setdefault(key, {})[int(step[i])] = i
    keys = sorted(k for k, v in samples.items() if all(s in v for s in range(1, horizon + 1)))
    if not keys:
        sys.exit("no sample has a prediction at every step")

    truth_of = {}
    err2 = np.empty((len(keys), horizon))  # squared error summed over the 7 components
    for n, (log_id, _) in enumerate(keys):
        if log_id not in truth_of:
            truth_of[log_id] = read_truth(args.store, log_id)
        truth = truth_of[log_id]
        rows = [samples[keys[n]][s] for s in range(1, horizon + 1)]
        p = pred[rows]
        try:
            q = np.stack([truth[int(t_ns[r])] for r in rows])
        except KeyError as e:
            sys.exit(f"log {log_id} has no frame at t_ns {e}")
        pos = ((p[:, :3] - q[:, :3]) ** 2).sum(axis=1)
        quat = np.minimum(((p[:, 3:] - q[:, 3:]) ** 2).sum(axis=1), ((p[:, 3:] + q[:, 3:]) ** 2).sum(axis=1))
        err2[n] = pos + quat

    terms = 7 * horizon
    pooled = np.sqrt(err2.sum() / (err2.size * 7))
    tartandrive = np.sqrt(err2[:, -1].mean())
    batches = [
        np.sqrt(err2[b : b + args.batch].sum() / (len(err2[b : b + args.batch]) * terms))
        for b in range(0, len(keys), args.batch)
    ]
    print(
        json.dumps(
            {
                "model_id": args.model_id,
                "samples": len(keys),
                "steps": horizon,
                "rmse_pooled": float(pooled),
                "rmse_tartandrive": float(tartandrive),
                "rmse_authors": float(np.mean(batches)),
                "authors_batches": len(batches),
            }
        )
    )


if __name__ == "__main__":
    main()
