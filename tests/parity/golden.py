"""Helpers shared by make_golden.py and check_export.py: the deterministic parameter rule that
the Rust tests reimplement (trainer/tests/parity.rs, `fill_by_rule`), and a minimal safetensors
reader/writer (the format is an 8-byte little-endian header length, a JSON header, raw data).

The rule makes fixtures small: weights are not stored but regenerated on both sides from the
parameter's name, so that only inputs and outputs go into git. For a tensor named `name` with n
elements, element i is u_i = 2 * (splitmix64(fnv1a64(name) + i) >> 11) / 2**53 - 1 in [-1, 1)
(computed in float64, then cast to float32), scaled by what the name says the tensor is.
"""

import json
import math
import struct

import numpy as np
import torch

M64 = (1 << 64) - 1


def fnv1a64(s: str) -> int:
    h = 0xCBF29CE484222325
    for b in s.encode():
        h ^= b
        h = (h * 0x100000001B3) & M64
    return h


def uniform(name: str, n: int) -> np.ndarray:
    """n values in [-1, 1), float64, a pure function of (name, i)."""
    with np.errstate(over="ignore"):
        z = np.arange(n, dtype=np.uint64) + np.uint64(fnv1a64(name))
        z = z + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53) * 2.0 - 1.0


def rule_values(name: str, shape) -> np.ndarray:
    """The value of parameter/buffer `name` of `shape` (float32)."""
    n = int(np.prod(shape)) if len(shape) else 1
    last = name.rsplit(".", 1)[-1]
    u = uniform(name, n)
    if last == "logit_scale":
        v = np.full(n, math.log(1 / 0.07))
    elif last == "relative_position_bias_table":
        v = 0.02 * u
    elif last == "running_mean":
        v = 0.1 * u
    elif last == "running_var":
        v = 1.0 + 0.5 * u
    elif len(shape) >= 2:
        fan_in = int(np.prod(shape[1:]))
        v = u / math.sqrt(fan_in)
    elif last == "weight":
        v = 1.0 + 0.1 * u
    else:
        v = 0.1 * u
    return v.astype(np.float32).reshape(shape)


def fill_by_rule(module: torch.nn.Module, prefix: str = ""):
    """Overwrites every floating parameter and buffer of `module` by the rule, named
    `prefix + state-dict name` (index buffers such as Swin's relative_position_index and
    BatchNorm's num_batches_tracked are left as they are)."""
    with torch.no_grad():
        for name, t in module.state_dict(keep_vars=True).items():
            if not t.dtype.is_floating_point:
                continue
            t.copy_(torch.from_numpy(rule_values(prefix + name, tuple(t.shape))))


def rule_images(name: str, b: int, h: int, w: int) -> torch.Tensor:
    """Deterministic u8 images (B, H, W, 3)."""
    u = uniform(name, b * h * w * 3)
    return torch.from_numpy(np.floor((u + 1.0) * 128.0).clip(0, 255).astype(np.uint8)).view(b, h, w, 3)


_DT = {torch.float32: "F32", torch.float64: "F64", torch.int64: "I64", torch.uint8: "U8"}
_NP = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "U8": np.uint8}


def save(path, tensors: dict, metadata: dict | None = None):
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        data = t.numpy().tobytes()
        header[name] = {"dtype": _DT[t.dtype], "shape": list(t.shape),
                        "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    if metadata:
        header["__metadata__"] = {k: str(v) for k, v in metadata.items()}
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for data in blobs:
            f.write(data)


def load(path) -> dict:
    """name → torch.Tensor (F32, F64, I64, U8)."""
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    base = 8 + n
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        if info["dtype"] not in _NP:
            raise ValueError(f"{path}: tensor {name} has dtype {info['dtype']}, which this reader does not handle")
        a, b = info["data_offsets"]
        arr = np.frombuffer(raw[base + a:base + b], dtype=_NP[info["dtype"]]).reshape(info["shape"])
        out[name] = torch.from_numpy(arr.copy())
    return out
