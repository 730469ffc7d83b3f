"""Writes the golden fixtures of the Rust parity tests (trainer/tests/parity.rs) into
tests/parity/fixtures/, from PyPI's torch==2.11.0 and torchvision==0.26.0 on the CPU.

    make parity-fixtures          # installs the two wheels into .cache/, then runs this

Weights and inputs are not stored: both sides regenerate them from names (golden.py,
`rule_values`), so the fixtures hold only outputs, gradients and optimiser results (budget:
under 2 MB in all, see trainer/README.md). What each file checks:

- swin_small: a torchvision SwinTransformer (dim 16, depths 2-2, heads 2-4, window 7) on a
  40×100 image: padding to window multiples, shifted windows with the mask in both stages
  (depth 2 each), patch merging of an odd width; eval forward.
- swin_t: torchvision's swin_t on the reference's 112×448 input, eval forward.
- sensors: the reference Sensor1DCNN and IMU2CLIP's encoder, 25 and 2 channels, full and short
  (left-padded) windows.
- heads: the reference projector (BatchNorm in train and eval mode, running statistics), the
  paper's 2-layer MLPs (projector, vision head, fusion), the reference fusion and vision head.
- full_reference / full_paper: the whole model of each architecture with a small Swin and
  width 32 (the production width is 128, covered by the module fixtures): embeddings in eval
  mode (also with the action masked), then one training step: the symmetric InfoNCE loss,
  every gradient, every parameter after one torch.optim.Adam step (lr 1e-3), and the BatchNorm
  statistics after the training forward.
- adam: torch.optim.Adam alone over three steps with given gradients (the third at another
  learning rate, as after an epoch boundary).
- clip4or_keys.json: names, shapes and dtypes of the reference CLIP4OR state dict (swin_t,
  width 128), which a strict load_state_dict requires of our export.
- informer: models.Informer (Informer2020 as the MCRL4OR authors ship it), 3 input channels, d_model 8, 3 heads
  (d_model not divisible by n_heads, as their 128 and 9), 2 encoder layers with distilling, 1
  decoder layer, factor 1 (so ProbSparse keeps 3 of 16 encoder queries), label_len 2 + pred_len
  6, mix, the frozen sensor feature added: its whole state dict (buffers included), the inputs,
  the sampled key indices of each ProbAttention, and for attn='prob' and attn='full' the eval
  output, then in training mode the output, a scalar loss, the gradients of the inputs and of
  every parameter, and the BatchNorm buffers after that forward (dynamics/tests/informer_parity.rs).
- informer_keys.json: names, shapes and dtypes of the authors' configuration's state dict
  (exp.py: seq_len 40, out_len 20, d_model 128, n_heads 9, d_ff 128, factor 4).
- sync_reference: the authors' synchronisation (reference_sync.py) of ~5 s of synthetic
  TartanDrive-like streams (jittered 400 Hz IMU; streams and camera starting in a later second
  than the IMU, one ending early), and 300 random per-second DTW cases
  (ingest/tests/sync_reference.rs reads it).
"""

import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn as nn
import torchvision

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import golden as g  # noqa: E402
import models as m  # noqa: E402
import reference_sync as rs  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures")
SMALL = dict(dim=16, depths=[2, 2], heads=[2, 4], sd=0.0)
META = {"torch": torch.__version__, "torchvision": torchvision.__version__}


def signal(name, b, t, c):
    """Deterministic raw sensor windows (B, T, C) with channel-dependent offsets and scales
    (the Rust tests compute the same in f64 before casting)."""
    u = g.uniform(name, b * t * c).reshape(b, t, c)
    ch = np.arange(c)
    scale = np.array([0.05, 0.5, 3.0, 20.0])[ch % 4]
    offset = 10.0 * (ch % 5) - 20.0
    return torch.from_numpy((u * scale + offset).astype(np.float32))


def vec(name, b, d):
    return torch.from_numpy(g.uniform(name, b * d).reshape(b, d).astype(np.float32))


def pixels(images_u8):
    return images_u8.permute(0, 3, 1, 2).float() / 255.0


def swin_fixtures():
    torch.manual_seed(0)
    net = m.swin_backbone(dict(SMALL, sd=0.2)).eval()
    g.fill_by_rule(net)
    img = g.rule_images("input.swin_small", 2, 40, 100)
    with torch.no_grad():
        out = net(pixels(img))
    g.save(os.path.join(OUT, "swin_small.safetensors"), {"output": out}, META)

    net = m.swin_backbone(None).eval()
    g.fill_by_rule(net)
    total = sum(float(t.double().sum()) for k, t in net.state_dict().items() if t.dtype.is_floating_point)
    img = g.rule_images("input.swin_t", 2, 112, 448)
    with torch.no_grad():
        out = net(pixels(img))
    g.save(os.path.join(OUT, "swin_t.safetensors"),
           {"output": out, "weight_sum": torch.tensor([total], dtype=torch.float64)}, META)


def sensor_fixtures():
    out = {}
    for c in (25, 2):
        full = signal(f"input.sensor{c}", 3, 240, c)
        short = signal(f"input.sensor{c}.short", 2, 200, c)
        for kind, net in (("ref", m.RefSensorCNN(c)), ("imu2clip", m.Imu2clipEncoder(c))):
            g.fill_by_rule(net, f"{kind}{c}.")
            net.eval()
            x = full
            if kind == "ref":
                # The reference encoder sees normalised windows.
                x = (full - full.mean(1, keepdim=True)) / full.std(1, keepdim=True).clamp_min(1.0)
            with torch.no_grad():
                out[f"{kind}{c}"] = net(x)
                xs = short
                if kind == "ref":
                    xs = (short - short.mean(1, keepdim=True)) / short.std(1, keepdim=True).clamp_min(1.0)
                out[f"{kind}{c}.short"] = net(xs)
    g.save(os.path.join(OUT, "sensors.safetensors"), out, META)


def head_fixtures():
    out = {}
    x = vec("input.heads", 8, 128)
    proj = m.ref_projector(128)
    g.fill_by_rule(proj, "ref_proj.")
    with torch.no_grad():
        proj.eval()
        out["ref_proj.eval"] = proj(x)
        proj.train()
        out["ref_proj.train"] = proj(x)
        for k, t in proj.state_dict().items():
            if k.endswith("running_mean") or k.endswith("running_var"):
                out[f"ref_proj.after.{k}"] = t.clone()
    for name, net, d_in in (("mlp_proj", m.mlp2(128, 128, 128), 128),
                            ("mlp_fusion", m.mlp2(256, 256, 128), 256),
                            ("mlp_head", m.mlp2(768, 768, 128), 768),
                            ("ref_cmb", nn.Linear(256, 128), 256),
                            ("ref_head", nn.Linear(768, 128), 768)):
        g.fill_by_rule(net, f"{name}.")
        with torch.no_grad():
            out[name] = net(vec(f"input.{name}", 8, d_in))
    g.save(os.path.join(OUT, "heads.safetensors"), out, META)


def full_fixture(arch):
    d, b = 32, 6
    make = m.Clip4orRef if arch == "reference" else m.Paper
    net = make(d=d, swin_cfg=SMALL)
    g.fill_by_rule(net)
    images = g.rule_images("input.full.images", b, 40, 100)
    state = signal("input.full.state", b, 240, 25)
    action = signal("input.full.action", b, 240, 2)

    def embed(model):
        if arch == "reference":
            return model.embed(*m.ref_preprocess(images, state, action))
        return model.embed(images, state, action)

    out = {}
    net.eval()
    with torch.no_grad():
        loc, scene, vision = embed(net)
        out.update({"eval.locomotion": loc, "eval.scene": scene, "eval.vision": vision})
        net.use_action = False
        out["eval.scene_mask_a"] = embed(net)[1]
        net.use_action = True
    net.train()
    loc, scene, _ = embed(net)
    loss = m.info_nce(loc, scene, net.logit_scale)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    opt.zero_grad()
    loss.backward()
    out["train.loss"] = loss.detach().reshape(1)
    for k, p in net.named_parameters():
        out[f"grad.{k}"] = p.grad.detach().clone()
    opt.step()
    for k, p in net.named_parameters():
        out[f"step.{k}"] = p.detach().clone()
    for k, t in net.state_dict().items():
        if k.endswith("running_mean") or k.endswith("running_var"):
            out[f"bn.{k}"] = t.clone()
    g.save(os.path.join(OUT, f"full_{arch}.safetensors"), out, META)


def adam_fixture():
    w = nn.Parameter(torch.from_numpy(g.uniform("adam.w", 1000).astype(np.float32)))
    opt = torch.optim.Adam([w], lr=1e-3)
    out = {}
    for step, (lr, scale) in enumerate(((1e-3, 1.0), (1e-3, 1e-3), (5e-4, 10.0)), start=1):
        for group in opt.param_groups:
            group["lr"] = lr
        grad = torch.from_numpy((g.uniform(f"adam.g{step}", 1000) * scale).astype(np.float32))
        w.grad = grad.clone()
        opt.step()
        out[f"w{step}"] = w.detach().clone()
    g.save(os.path.join(OUT, "adam.safetensors"), out, META)


def key_list():
    net = m.Clip4orRef(d=128, swin_cfg=None)
    sd = net.state_dict()
    keys = [[k, list(t.shape), str(t.dtype).replace("torch.", "")] for k, t in sd.items()]
    index = sd["vision_encoder.0.features.1.0.attn.relative_position_index"]
    checksum = int(((torch.arange(index.numel()) + 1) * index).sum())
    with open(os.path.join(OUT, "clip4or_keys.json"), "w") as f:
        f.write('{"torch": %s, "relative_position_index_checksum": %d, "keys": [\n' % (json.dumps(torch.__version__), checksum))
        f.write(",\n".join(json.dumps(k) for k in keys))
        f.write("\n]}\n")


# name → (first stamp s, rate Hz, last stamp s, channels); the IMU is the reference.
SYNC_STREAMS = {
    "imu": (100.93, 400.0, 106.5, 6),
    "cmd": (101.02, 100.0, 106.4, 2),
    "controls": (100.95, 50.0, 106.4, 2),
    "shock": (100.96, 50.0, 106.45, 4),
    "odom_pos": (100.94, 50.0, 106.45, 3),
    "odom_quat": (100.94, 50.0, 106.45, 4),
    "rpm": (100.97, 50.0, 105.6, 4),
    "camera": (101.05, 10.0, 106.4, 0),
}


def sync_streams():
    """Deterministic stamps (ns, jittered, strictly increasing) and f32 values per stream."""
    out = {}
    for name, (t0, hz, t1, c) in SYNC_STREAMS.items():
        n = int((t1 - t0) * hz) + 1
        jitter = g.uniform(f"sync.{name}.jitter", n) * (0.25e9 / hz)
        base = np.arange(n) * (1e9 / hz) + t0 * 1e9
        stamps = np.round(base + jitter).astype(np.int64)
        if name.startswith("odom"):
            # Both odometry streams come from one topic: the same stamps.
            stamps = out["odom_pos"][0] if name == "odom_quat" else stamps
            jitter = None
        values = g.uniform(f"sync.{name}.values", n * max(c, 1)).reshape(n, max(c, 1))[:, :c]
        if name == "controls":
            values = (values + 1.0) * 50.0  # pedals 0..100: brake_on / throttle_on flip
        if name == "odom_pos":
            values = values * 5.0 + np.array([500.0, -200.0, 30.0])
        out[name] = (stamps, values.astype(np.float32))
    return out


def sync_fixture():
    streams = sync_streams()
    imu_t = [int(t) for t in streams["imu"][0]]
    others = {k: [int(t) for t in v[0]] for k, v in streams.items() if k != "imu"}
    rows = rs.reference_rows(imu_t, others)
    out = {}
    for name, (t, v) in streams.items():
        out[f"{name}.t"] = torch.from_numpy(t)
        out[f"{name}.v"] = torch.from_numpy(v)
    out["rows.imu"] = torch.tensor([r for r, _ in rows], dtype=torch.int64)
    for name in others:
        out[f"rows.{name}"] = torch.tensor([idx[name] for _, idx in rows], dtype=torch.int64)
    # Random per-second DTW cases, concatenated.
    rng = np.random.default_rng(7)
    a_all, b_all, m_all, a_len, b_len = [], [], [], [], []
    for case in range(300):
        m = int(rng.integers(1, 41))
        n = int(rng.integers(1, 13))
        a = np.sort(rng.integers(0, NS_PER_S, m))
        b = np.sort(rng.integers(0, NS_PER_S, n))
        if case % 10 == 0:
            b[:] = b[0]  # repeated values
        match = rs.dtw_match([int(x) for x in a], [int(x) for x in b])
        a_all += list(a)
        b_all += list(b)
        m_all += [-1 if j is None else j for j in match]
        a_len.append(m)
        b_len.append(n)
    out["dtw.a"] = torch.tensor(a_all, dtype=torch.int64)
    out["dtw.b"] = torch.tensor(b_all, dtype=torch.int64)
    out["dtw.match"] = torch.tensor(m_all, dtype=torch.int64)
    out["dtw.a_len"] = torch.tensor(a_len, dtype=torch.int64)
    out["dtw.b_len"] = torch.tensor(b_len, dtype=torch.int64)
    g.save(os.path.join(OUT, "sync_reference.safetensors"), out, META)


NS_PER_S = 1_000_000_000


INFORMER_SMALL = dict(enc_in=3, dec_in=2, c_out=7, seq_len=16, label_len=2, out_len=6, factor=1,
                      d_model=8, n_heads=3, e_layers=2, d_layers=1, d_ff=8, dropout=0.0,
                      activation="gelu", distil=True, mix=True, max_len=16, temporal_size=4)


def informer_loss(y):
    return (y ** 2).mean() + y.mean()


def informer_fixture():
    torch.manual_seed(26)
    base = m.Informer(**INFORMER_SMALL, attn="prob")
    with torch.no_grad():
        for name, bn in base.named_modules():
            if isinstance(bn, nn.BatchNorm1d):
                bn.weight.copy_(1 + 0.1 * torch.randn_like(bn.weight))
                bn.bias.copy_(0.1 * torch.randn_like(bn.bias))
                bn.running_mean.copy_(0.1 * torch.randn_like(bn.running_mean))
                bn.running_var.copy_(1 + 0.5 * torch.rand_like(bn.running_var))
                bn.num_batches_tracked.fill_(3)
    state = {k: v.clone() for k, v in base.state_dict().items()}
    b = 2
    inputs = {"x_enc": torch.randn(b, 16, 3), "x_dec": torch.randn(b, 8, 2), "sensor": torch.randn(b, 8)}
    out = {f"state.{k}": v for k, v in state.items()}
    out.update({f"input.{k}": v for k, v in inputs.items()})
    samples = {}
    for name, mod in base.named_modules():
        if isinstance(mod, m.ProbAttention):
            lq = 16 if name.startswith("encoder.attn_layers.0") else 8
            samples[name] = torch.randint(lq, (lq, m.sparse_count(1, lq)))
            out[f"samples.{name}"] = samples[name]
    for attn in ("prob", "full"):
        net = m.Informer(**INFORMER_SMALL, attn=attn)
        net.load_state_dict(state, strict=True)
        for name, mod in net.named_modules():
            if isinstance(mod, m.ProbAttention):
                mod.samples = samples[name]
        net.eval()
        with torch.no_grad():
            out[f"{attn}.eval.output"] = net(inputs["x_enc"], inputs["x_dec"], inputs["sensor"])
        net.train()
        x = {k: v.clone().requires_grad_(True) for k, v in inputs.items()}
        y = net(x["x_enc"], x["x_dec"], x["sensor"])
        loss = informer_loss(y)
        loss.backward()
        out[f"{attn}.train.output"] = y.detach()
        out[f"{attn}.loss"] = loss.detach().reshape(1)
        for k, v in x.items():
            out[f"{attn}.grad.input.{k}"] = v.grad
        for k, p in net.named_parameters():
            if p.grad is not None:
                out[f"{attn}.grad.state.{k}"] = p.grad
        for k, v in net.state_dict().items():
            if ".norm." in k and "conv_layers" in k:
                out[f"{attn}.after_train.{k}"] = v.clone()
    g.save(os.path.join(OUT, "informer.safetensors"), out, dict(META, config=json.dumps(INFORMER_SMALL)))

    authors = m.Informer(enc_in=27, dec_in=2, c_out=7, seq_len=40, label_len=0, out_len=20,
                         factor=4, d_model=128, n_heads=9, d_ff=128, dropout=0.0)
    keys = {k: {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", "")}
            for k, v in authors.state_dict().items()}
    with open(os.path.join(OUT, "informer_keys.json"), "w") as f:
        json.dump(keys, f, indent=0, sort_keys=True)
        f.write("\n")


def main():
    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    torch.use_deterministic_algorithms(True)
    os.makedirs(OUT, exist_ok=True)
    if sys.argv[1:] == ["informer"]:
        informer_fixture()  # `make_golden.py informer`: this fixture alone
        return
    informer_fixture()
    swin_fixtures()
    sensor_fixtures()
    head_fixtures()
    full_fixture("reference")
    full_fixture("paper")
    adam_fixture()
    key_list()
    sync_fixture()
    total = sum(os.path.getsize(os.path.join(OUT, f)) for f in os.listdir(OUT))
    print(f"wrote {len(os.listdir(OUT))} fixtures, {total / 1e6:.2f} MB, to {OUT} "
          f"(torch {torch.__version__}, torchvision {torchvision.__version__})")


if __name__ == "__main__":
    main()
