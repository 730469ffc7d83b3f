"""Checks our PyTorch Informer (models.py) against the MCRL4OR authors' own Informer2020 code,
which is not part of this repository: pass the folder that holds their `Informer2020/`
(github 1uciusy/CLIP4OR, branch MCRL4OR), e.g.

    git -C CLIP4OR archive MCRL4OR Informer2020 | tar -x -C /tmp/authors
    PYTHONPATH=.cache/torch-py-2.11 .venv/bin/python tests/parity/check_informer_reference.py /tmp/authors

Their model is built with exp.py's arguments (and a small one with distilling, factor 1 and
label_len 2), its state dict loaded strictly into ours, `torch.randint` in their attn.py
replaced by the same index tables ours is given, and the outputs (eval and training mode, with
the frozen sensor feature) and the gradients of a scalar loss w.r.t. the inputs and every
parameter compared. Prints the largest differences; exits non-zero above 1e-5.
"""

import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import models as m  # noqa: E402

TOL = 1e-5


def compare(theirs_cls, attn_mod, kw, seq_len, dec_len, batch=3):
    torch.manual_seed(11)
    theirs = theirs_cls(**kw)
    ours = m.Informer(**kw)
    ours.load_state_dict(theirs.state_dict(), strict=True)
    probs = [mod for _, mod in ours.named_modules() if isinstance(mod, m.ProbAttention)]
    tables = []
    lens = []
    length = seq_len
    for i in range(kw.get("e_layers", 3)):
        lens.append(length)
        if kw.get("distil", True) and i + 1 < kw.get("e_layers", 3):
            length = (length - 1) // 2 + 1
    lens += [dec_len] * kw.get("d_layers", 2)
    for mod, n in zip(probs, lens):
        mod.samples = torch.randint(n, (n, m.sparse_count(kw["factor"], n)))
        tables.append(mod.samples)
    queue = []
    real_randint = torch.randint

    def fake_randint(high, size):
        t = queue.pop(0)
        assert t.shape == tuple(size) and int(t.max()) < high, (t.shape, size, high)
        return t

    x_enc = torch.randn(batch, seq_len, kw["enc_in"])
    x_dec = torch.randn(batch, dec_len, kw["dec_in"])
    sensor = torch.randn(batch, kw["d_model"])
    marks_e = torch.zeros(batch, seq_len, 4, dtype=torch.long)
    marks_d = torch.zeros(batch, dec_len, 4, dtype=torch.long)
    worst = {}
    attn_mod.torch.randint = fake_randint
    try:
        for train in (False, True):
            theirs.train(train)
            ours.train(train)
            ins_t = [t.clone().requires_grad_(True) for t in (x_enc, x_dec, sensor)]
            ins_o = [t.clone().requires_grad_(True) for t in (x_enc, x_dec, sensor)]
            queue[:] = list(tables) if kw.get("attn", "prob") == "prob" else []
            yt = theirs(ins_t[0], marks_e, ins_t[1], marks_d, pretrain_sensor=ins_t[2])
            yo = ours(ins_o[0], ins_o[1], ins_o[2])
            worst[f"output (train={train})"] = (yt - yo).abs().max().item()
            if train:
                ((yt ** 2).mean() + yt.mean()).backward()
                ((yo ** 2).mean() + yo.mean()).backward()
                worst["input gradients"] = max((a.grad - b.grad).abs().max().item() for a, b in zip(ins_t, ins_o))
                po = dict(ours.named_parameters())
                d = 0.0
                for k, p in theirs.named_parameters():
                    assert (p.grad is None) == (po[k].grad is None), k
                    if p.grad is not None:
                        d = max(d, (p.grad - po[k].grad).abs().max().item())
                worst["parameter gradients"] = d
    finally:
        attn_mod.torch.randint = real_randint
    return worst


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    sys.path.insert(0, sys.argv[1])
    from Informer2020.models import attn as attn_mod
    from Informer2020.models.model import Informer as Theirs

    authors = dict(enc_in=27, dec_in=2, c_out=7, seq_len=40, label_len=0, out_len=20, factor=4,
                   d_model=128, n_heads=9, d_ff=128, dropout=0.0)
    small = dict(enc_in=3, dec_in=2, c_out=7, seq_len=16, label_len=2, out_len=6, factor=1, d_model=8,
                 n_heads=3, e_layers=2, d_layers=1, d_ff=8, dropout=0.0)
    bad = False
    for name, kw, seq_len, dec_len in [
        ("exp.py's configuration, attn='prob'", authors, 40, 20),
        ("exp.py's configuration, attn='full'", dict(authors, attn="full"), 40, 20),
        ("small, attn='prob'", small, 16, 8),
        ("small, attn='full'", dict(small, attn="full"), 16, 8),
    ]:
        worst = compare(Theirs, attn_mod, kw, seq_len, dec_len)
        print(name + ": " + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()))
        bad |= any(v > TOL for v in worst.values())
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
