"""The mcrl-trainer model in PyTorch, to compare training-step throughput with
`cargo run --release -p mcrl-trainer --example throughput` (same arch, preset, batch, threads,
machine). The networks are tests/parity/models.py's (`Paper`, `Clip4orRef`), the ones the
parity tests prove equal to ours; the step is forward (with each arch's preprocessing),
symmetric InfoNCE, backward and torch.optim.Adam, without gradient clipping unless
--grad-clip is given (as `mcrl train`). Random inputs already on the device; prints one JSON
line.

Under torchrun (WORLD_SIZE > 1) each process is one DDP rank over Gloo (`--batch` per rank,
DDP's default buckets): `--negatives local` (default) is plain DDP, each rank's InfoNCE over
its own batch; `--negatives global` all-gathers the embeddings with gradients
(torch.distributed.nn.all_gather) as CLIP does. Rank 0 prints samples/s over all ranks.

    PYTHONPATH=.cache/torch-py-2.11 .venv/bin/python benches/trainer/torch_baseline.py \
        --arch paper --preset swin-micro --batch 16 --threads 2
"""
import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "parity"))
import models as m  # noqa: E402

PRESETS = {
    "swin-t": (None, (112, 448)),
    "swin-micro": (dict(dim=32, depths=[1, 1, 2, 1], heads=[1, 2, 4, 8], sd=0.1), (112, 448)),
    "swin-nano": (dict(dim=16, depths=[1, 1, 1, 1], heads=[1, 2, 2, 4], sd=0.0), (28, 112)),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", default="paper", choices=["paper", "reference"])
    ap.add_argument("--preset", default="swin-micro", choices=PRESETS)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--grad-clip", type=float, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--negatives", default="local", choices=["local", "global"])
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cfg, (h, w) = PRESETS[a.preset]
    dev = torch.device(a.device)
    model = (m.Paper if a.arch == "paper" else m.Clip4orRef)(d=128, swin_cfg=cfg).to(dev).train()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    core = model
    if world > 1:
        import torch.distributed as dist
        import torch.distributed.nn as dist_nn

        dist.init_process_group("gloo")
        model = torch.nn.parallel.DistributedDataParallel(core)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def gathered(x):
        if world > 1 and a.negatives == "global":
            return torch.cat(dist_nn.all_gather(x), 0)
        return x
    img = torch.randint(0, 256, (a.batch, h, w, 3), dtype=torch.uint8, device=dev)
    state = torch.randn(a.batch, 240, 25, device=dev)
    action = torch.randn(a.batch, 240, 2, device=dev)

    # DDP hooks the gradients of what its forward() returns: `embed` is the forward.
    core.forward = core.embed

    def embed():
        if a.arch == "reference":
            return model(*m.ref_preprocess(img, state, action))
        return model(img, state, action)

    sync = (lambda: torch.cuda.synchronize()) if dev.type == "cuda" else (lambda: None)
    phases = [0.0, 0.0, 0.0]  # forward with the loss, backward, optimiser (seconds)
    for i in range(a.warmup + a.steps):
        if i == a.warmup:
            sync()
            t0 = time.perf_counter()
            phases = [0.0, 0.0, 0.0]
        tp = time.perf_counter()
        loc, scene, _ = embed()
        loss = m.info_nce(gathered(loc), gathered(scene), core.logit_scale)
        sync()
        phases[0] += time.perf_counter() - tp
        tp = time.perf_counter()
        opt.zero_grad(set_to_none=False)
        loss.backward()
        sync()
        phases[1] += time.perf_counter() - tp
        tp = time.perf_counter()
        if a.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), a.grad_clip)
        opt.step()
        last = loss.item()
        phases[2] += time.perf_counter() - tp
    sync()
    secs = time.perf_counter() - t0
    if world > 1 and int(os.environ.get("RANK", "0")) != 0:
        return
    print(json.dumps({
        "impl": "pytorch", "version": torch.__version__, "arch": a.arch, "preset": a.preset,
        "batch": a.batch, "threads": a.threads, "device": a.device, "grad_clip": a.grad_clip,
        "parameters": sum(q.numel() for q in core.parameters()),
        "world_size": world, "negatives": a.negatives if world > 1 else None,
        "steps": a.steps, "step_samples_per_s": a.steps * a.batch * world / secs, "last_loss": last,
        "phase_ms": {k: 1e3 * v / a.steps for k, v in zip(("forward", "backward", "optimizer"), phases)},
    }))


if __name__ == "__main__":
    main()
