#!/usr/bin/env python3
"""Writes tests/parity/fixtures/authors_sampling.json: one 240-frame window of 27 channels and
what the MCRL4OR authors' `exp.py` `EXP.data_preprocess` makes of it (github 1uciusy/CLIP4OR,
branch MCRL4OR), recomputed with numpy in their own operations and order, batch of one:

    s.reshape((b, 4, -1, n)).mean(1)          # "10 Hz": step j = mean of frames j, j+60, j+120, j+180
    s[:, 1:, 16:19] -= s[:, :-1, 16:19]       # (from the undifferenced values); step 0 := 0
    std, mean = std_mean(s[:, :40], unbiased) ; std = max(std, 1)
    s_train = (s[:, :40] - mean) / std ; action = s[:, 39:59, :2] ; traj_gt = s[:, 40:, 16:23]

`dynamics/src/authors.rs` (test `matches_the_numpy_recomputation`) must give the same within
1e-5. The window is a random walk in every channel so that no step is trivial.

    .venv/bin/python tests/dynamics/authors_sampling.py
"""
import json
from pathlib import Path

import numpy as np


def data_preprocess(sensor):
    s = sensor.astype(np.float32)
    b, t, n = s.shape
    s = s.reshape((b, 4, -1, n)).mean(1)
    diff = s[:, 1:, 16:19] - s[:, :-1, 16:19]
    s[:, 1:, 16:19] = diff
    s[:, :1, 16:19] = s[:, :1, 16:19] - s[:, :1, 16:19]
    mean = s[:, :40, :].mean(1, keepdims=True)
    std = s[:, :40, :].std(1, ddof=1, keepdims=True)
    std = np.maximum(std, np.ones(std.shape, dtype=np.float32))
    s_train = (s[:, :40, :] - mean) / std
    action = (s[:, 39:59, :2] - mean[:, :, :2]) / std[:, :, :2]
    traj_gt = (s[:, 40:, 16:16 + 7] - mean[:, :, 16:16 + 7]) / std[:, :, 16:16 + 7]
    return s_train, action, traj_gt, mean, std


def main():
    rng = np.random.default_rng(26)
    scale = rng.uniform(0.1, 5.0, size=27).astype(np.float32)
    window = np.cumsum(rng.normal(size=(240, 27)).astype(np.float32) * scale, axis=0).astype(np.float32)
    s_train, action, traj_gt, mean, std = data_preprocess(window[None])
    flat = lambda a: [float(x) for x in np.asarray(a, dtype=np.float32).ravel()]
    out = {
        "window": flat(window),
        "history": flat(s_train),
        "decoder_action": flat(action),
        "target": flat(traj_gt),
        "mean": flat(mean),
        "std": flat(std),
    }
    path = Path(__file__).resolve().parents[1] / "parity" / "fixtures" / "authors_sampling.json"
    path.write_text(json.dumps(out))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
