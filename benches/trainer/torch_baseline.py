"""The mcrl-trainer model in PyTorch, to compare training-step throughput with
`cargo run -p mcrl-trainer --example throughput` (same preset, batch, threads, machine).

Same architecture: torchvision's SwinTransformer (v1) with the preset's sizes and a 2-layer MLP
head to 128, the reference Sensor1DCNN for state (25 ch) and action (2 ch), per-sample/channel
normalisation, fusion MLP, BatchNorm projectors, learnable temperature, symmetric InfoNCE,
Adam + clip_grad_norm_(1.0). Random inputs already on the device; prints one JSON line.

    PYTHONPATH=.cache/bench-py python3 benches/trainer/torch_baseline.py --preset swin-micro --batch 16 --threads 2

(`.cache/bench-py`: `pip install --target .cache/bench-py torch==2.11.0` plus
`pip install --no-deps --target .cache/bench-py torchvision==0.26.0`.)
"""
import argparse, json, math, time

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.models.swin_transformer import SwinTransformer

PRESETS = {
    "swin-t": dict(hw=(112, 448), dim=96, depths=[2, 2, 6, 2], heads=[3, 6, 12, 24], sd=0.2),
    "swin-micro": dict(hw=(112, 448), dim=32, depths=[1, 1, 2, 1], heads=[1, 2, 4, 8], sd=0.1),
    "swin-nano": dict(hw=(28, 112), dim=16, depths=[1, 1, 1, 1], heads=[1, 2, 2, 4], sd=0.0),
}


def normalise(x):  # (B, T, C): (x - mean_t) / max(std_t, 1)
    return (x - x.mean(1, keepdim=True)) / x.std(1, keepdim=True).clamp_min(1.0)


class Sensor1DCNN(nn.Module):
    def __init__(self, c):
        super().__init__()
        conv = lambda i, o, k, pad=True: nn.Conv1d(i, o, k, padding=(k - 1) // 2 if pad else 0,
                                                   padding_mode="replicate" if pad else "zeros")
        self.gn0, self.conv0 = nn.GroupNorm(4, 240), conv(c, 128, 11)
        self.gn1, self.conv1 = nn.GroupNorm(4, 128), conv(128, 128, 5)
        self.gn2, self.conv2 = nn.GroupNorm(4, 128), conv(128, 128, 5)
        self.gn3, self.conv3 = nn.GroupNorm(1, 128), conv(128, 128, 3, pad=False)

    def forward(self, x):
        x = self.gn0(normalise(x)).transpose(1, 2)
        x = F.avg_pool1d(F.gelu(self.conv0(x)), 5)
        x = F.avg_pool1d(F.gelu(self.conv1(self.gn1(x))), 4)
        x = F.avg_pool1d(F.gelu(self.conv2(self.gn2(x))), 4)
        return F.gelu(self.conv3(self.gn3(x))).flatten(1)


def projector(d=128):
    return nn.Sequential(nn.Linear(d, d), nn.BatchNorm1d(d), nn.GELU(), nn.Linear(d, d),
                         nn.BatchNorm1d(d), nn.GELU(), nn.Linear(d, d))


class Mcrl(nn.Module):
    def __init__(self, p):
        super().__init__()
        self.vision = SwinTransformer(patch_size=[4, 4], embed_dim=p["dim"], depths=p["depths"],
                                      num_heads=p["heads"], window_size=[7, 7],
                                      stochastic_depth_prob=p["sd"])
        c = p["dim"] * 2 ** (len(p["depths"]) - 1)
        self.vision.head = nn.Sequential(nn.Linear(c, c), nn.GELU(), nn.Linear(c, 128))
        self.state_encoder, self.action_encoder = Sensor1DCNN(25), Sensor1DCNN(2)
        self.fusion = nn.Sequential(nn.Linear(256, 256), nn.GELU(), nn.Linear(256, 128))
        self.state_projector, self.scene_projector = projector(), projector()
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, img, state, action):
        x = (img.permute(0, 3, 1, 2).float() / 255.0 - self.mean) / self.std
        v = F.normalize(self.vision(x), dim=-1)
        a = F.normalize(self.action_encoder(action), dim=-1)
        scene = F.normalize(self.scene_projector(self.fusion(torch.cat([v, a], 1))), dim=-1)
        loc = F.normalize(self.state_projector(F.normalize(self.state_encoder(state), dim=-1)), dim=-1)
        logits = loc @ scene.t() * self.logit_scale.exp()
        labels = torch.arange(len(loc), device=loc.device)
        return (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels)) / 2


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="swin-micro", choices=PRESETS)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    p = PRESETS[a.preset]
    dev = torch.device(a.device)
    model = Mcrl(p).to(dev).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    h, w = p["hw"]
    img = torch.randint(0, 256, (a.batch, h, w, 3), dtype=torch.uint8, device=dev)
    state = torch.randn(a.batch, 240, 25, device=dev)
    action = torch.randn(a.batch, 240, 2, device=dev)
    sync = (lambda: torch.cuda.synchronize()) if dev.type == "cuda" else (lambda: None)
    for i in range(a.warmup + a.steps):
        if i == a.warmup:
            sync()
            t0 = time.perf_counter()
        loss = model(img, state, action)
        opt.zero_grad(set_to_none=False)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        last = loss.item()
    sync()
    secs = time.perf_counter() - t0
    print(json.dumps({
        "impl": "pytorch " + torch.__version__, "preset": a.preset, "batch": a.batch,
        "threads": a.threads, "device": a.device,
        "parameters": sum(q.numel() for q in model.parameters()),
        "steps": a.steps, "step_samples_per_s": a.steps * a.batch / secs, "last_loss": last,
    }))


if __name__ == "__main__":
    main()
