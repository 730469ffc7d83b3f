"""Loads a `--arch reference` model's export into the authors' CLIP4OR module as described in
models.py (strict load_state_dict) and checks that, on the store's triplets, it gives the
embeddings `mcrl embed` wrote: scene = their `av_emb`, locomotion = their `state_emb`, vision
= their `vf` (cosine >= --min-cosine for every triplet). Prints one JSON line; exits 1 on a
mismatch. Run by trainer/tests/export_pytorch.rs with the torch of `make parity-deps`:

    PYTHONPATH=.cache/torch-py-2.11 .venv/bin/python tests/parity/check_export.py \
        --store STORE --model-id ID [--limit 16]

Reads Parquet with pyarrow and decodes JPEGs with Pillow (an independent decoder from the
Rust one; see --min-cosine).
"""

import argparse
import glob
import io
import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq
import torch
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import golden as g  # noqa: E402
import models as m  # noqa: E402


def triplets(store, limit):
    files = sorted(glob.glob(os.path.join(store, "triplets", "split=*", "log=*", "*.parquet")))
    rows = []
    for f in files:
        if os.path.basename(f).startswith((".", "_")):
            continue
        t = pq.read_table(f, columns=["triplet_id", "image", "state", "action"]).to_pylist()
        rows.extend(t)
        if len(rows) >= limit:
            break
    return rows[:limit]


def embeddings(store, model_id):
    files = glob.glob(os.path.join(store, "embeddings", f"model={model_id}", "**", "*.parquet"), recursive=True)
    out = {}
    for f in files:
        for r in pq.read_table(f).to_pylist():
            out[r["triplet_id"]] = r
    return out


def cosine(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--store", required=True)
    ap.add_argument("--model-id", required=True)
    ap.add_argument("--limit", type=int, default=16)
    ap.add_argument("--min-cosine", type=float, default=0.9999)
    a = ap.parse_args()
    torch.set_num_threads(2)

    sd = g.load(os.path.join(a.store, "models", a.model_id, "export", "clip4or.safetensors"))
    net = m.Clip4orRef(d=128, swin_cfg=None)
    net.load_state_dict(sd, strict=True)
    net.eval()

    rows = triplets(a.store, a.limit)
    stored = embeddings(a.store, a.model_id)
    if not rows:
        print(json.dumps({"ok": False, "error": f"no triplets under {a.store}"}))
        return 1
    images = torch.stack([torch.from_numpy(np.array(Image.open(io.BytesIO(r["image"])).convert("RGB")))
                          for r in rows])
    state = torch.tensor([r["state"] for r in rows], dtype=torch.float32).view(len(rows), 240, 25)
    action = torch.tensor([r["action"] for r in rows], dtype=torch.float32).view(len(rows), 240, 2)
    with torch.no_grad():
        loc, scene, vision = net.embed(*m.ref_preprocess(images, state, action))
    worst = {"locomotion": 1.0, "scene": 1.0, "vision": 1.0}
    for i, r in enumerate(rows):
        e = stored.get(r["triplet_id"])
        if e is None:
            print(json.dumps({"ok": False, "error": f"no stored embedding for {r['triplet_id']}"}))
            return 1
        for name, mine in (("locomotion", loc), ("scene", scene), ("vision", vision)):
            if e.get(name) is not None:
                worst[name] = min(worst[name], cosine(mine[i].numpy(), e[name]))
    ok = all(v >= a.min_cosine for v in worst.values())
    print(json.dumps({"ok": ok, "triplets": len(rows), "strict_load": True,
                      "min_cosine": worst, "torch": torch.__version__}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
