"""PyTorch descriptions of the networks mcrl-trainer implements, written for the parity tests.

Nothing here is copied from the authors' repositories; every module is written from a prose
description of what the published code computes, with the parameter names that published code
gives its state dict (so that a state dict saved by one loads into the other, strict):

- ``RefSensorCNN``: the MCRL4OR authors' ``Sensor1DCNN`` (github 1uciusy/CLIP4OR, branch MCRL4OR,
  ``model/clip4or.py``). Input (B, T, C), left-padded to 240 steps by repeating the first
  step. Four stages; before each, a GroupNorm whose "channels" are the *time steps* of the
  (B, T, C) layout (4 groups over 240, 48 and 12 steps, 1 group over 3), then, on (B, C, T),
  Conv1d(C→d, k11, replicate padding 5) → GELU → AvgPool(5); Conv1d(d→d, k5, replicate 2) →
  GELU → AvgPool(4), twice; Conv1d(d→d, k3, no padding) → GELU, leaving one step: (B, d).
- ``ref_projector``: their ``get_proj``: Linear → BatchNorm1d → GELU → Linear → BatchNorm1d →
  GELU → Linear, all d wide.
- ``Clip4orRef``: their ``CLIP4OR`` module: ``vision_encoder`` = (torchvision Swin with an
  identity head, Linear(768, d)), ``vision_projector``, ``action_encoder`` (2 channels),
  ``action_projector``, ``action_vision_cmb`` = Linear(2d, d), ``state_encoder`` (25 channels),
  ``state_projector``, ``logit_scale``. Every encoder and projector output is divided by its L2
  norm; the scene (their ``av_emb``) is cmb(cat(vision, action)) normalised; locomotion (their
  ``state_emb``) is the projected state normalised. Without action (their ``use_action=False``)
  the action embedding is a zero vector.
- ``ref_preprocess``: their training script's input handling (``exp.py``, ``pretrain``): pixels
  in [0, 1] without mean/std; the 27 sensor channels normalised per sample and channel over
  time, ``(x - mean) / max(std, 1)`` with the unbiased std.
- ``Imu2clipEncoder``: IMU2CLIP's published sensor encoder (facebookresearch/imu2clip,
  ``lib/imu_models.py``, ``MW2StackRNNPooling``): GroupNorm on the input channels, three blocks of
  Conv1d(dilation 2, no bias) → MaxPool1d(3) (widths 32: kernels 10, 5, 5), GroupNorm(4, 32), a
  one-layer GRU to d whose last hidden state is the output. Deviations, both forced by our
  inputs (see trainer/README.md): the input GroupNorm has one group per channel (25 or 2
  channels do not split into IMU2CLIP's 2 groups of 3; one group per channel is the paper's
  instance normalisation of the state input), and the GRU runs over the remaining time steps
  (the published module hands it the (B, 32, T') map, which only works when T' = 32, i.e. its
  1000-sample windows; on 240 steps T' = 4). Parameter names and shapes are IMU2CLIP's.
- ``Informer`` and its parts (``DataEmbedding``, ``ProbAttention``, ``FullAttention``,
  ``AttentionLayer``, ``ConvLayer``, ``EncoderLayer``, ``Encoder``, ``DecoderLayer``,
  ``Decoder``): Informer2020 as the MCRL4OR authors ship it (same repository and branch,
  ``Informer2020/models/``), described at the class definitions below.
- ``Paper``: the paper's text (§3.3, §5.1): Swin with a 2-layer MLP head, IMU2CLIP encoders,
  2-layer MLP projectors on the three encoders, a 2-layer MLP fusion, cosine similarity; the
  ImageNet mean/std normalisation of pixels.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.models.swin_transformer import SwinTransformer, swin_t

WINDOW = 240
LOGIT_SCALE_INIT = math.log(1 / 0.07)


def left_pad(x, steps=WINDOW):
    """(B, T, C) → (B, steps, C), repeating the first step in front."""
    t = x.shape[1]
    if t >= steps:
        return x[:, t - steps:]
    return torch.cat([x[:, :1].expand(-1, steps - t, -1), x], dim=1)


def l2(x):
    return x / torch.norm(x, dim=1, keepdim=True)


class RefSensorCNN(nn.Module):
    def __init__(self, c_in, d=128, steps=WINDOW):
        super().__init__()
        self.steps = steps
        rep = dict(padding_mode="replicate")
        self.gn1 = nn.GroupNorm(4, steps)
        self.block1 = nn.Sequential(nn.Conv1d(c_in, d, 11, padding=5, **rep), nn.GELU(), nn.AvgPool1d(5))
        self.gn2 = nn.GroupNorm(4, steps // 5)
        self.block2 = nn.Sequential(nn.Conv1d(d, d, 5, padding=2, **rep), nn.GELU(), nn.AvgPool1d(4))
        self.gn3 = nn.GroupNorm(4, steps // 20)
        self.block3 = nn.Sequential(nn.Conv1d(d, d, 5, padding=2, **rep), nn.GELU(), nn.AvgPool1d(4))
        self.gn4 = nn.GroupNorm(1, steps // 80)
        self.block4 = nn.Sequential(nn.Conv1d(d, d, 3), nn.GELU())

    def forward(self, x):
        x = left_pad(x, self.steps)
        for norm, block in [(self.gn1, self.block1), (self.gn2, self.block2),
                            (self.gn3, self.block3), (self.gn4, self.block4)]:
            # The norm sees (B, T, C): its channel axis is time.
            x = block(norm(x).transpose(1, 2)).transpose(1, 2)
        return x.reshape(x.shape[0], -1)


def ref_projector(d=128):
    return nn.Sequential(nn.Linear(d, d), nn.BatchNorm1d(d), nn.GELU(), nn.Linear(d, d),
                         nn.BatchNorm1d(d), nn.GELU(), nn.Linear(d, d))


def swin_backbone(cfg=None):
    """torchvision's swin_t, or a SwinTransformer of `cfg`, with the classifier removed."""
    if cfg is None:
        net = swin_t()
    else:
        net = SwinTransformer(patch_size=[4, 4], embed_dim=cfg["dim"], depths=cfg["depths"],
                              num_heads=cfg["heads"], window_size=[7, 7],
                              stochastic_depth_prob=cfg.get("sd", 0.0))
    net.head = nn.Identity()
    return net


def swin_out_dim(cfg=None):
    return 768 if cfg is None else cfg["dim"] * 2 ** (len(cfg["depths"]) - 1)


class Clip4orRef(nn.Module):
    def __init__(self, d=128, swin_cfg=None, use_action=True):
        super().__init__()
        self.use_action = use_action
        self.action_encoder = RefSensorCNN(2, d)
        self.action_projector = ref_projector(d)
        self.action_vision_cmb = nn.Linear(2 * d, d)
        self.vision_encoder = nn.Sequential(swin_backbone(swin_cfg), nn.Linear(swin_out_dim(swin_cfg), d))
        self.vision_projector = ref_projector(d)
        self.state_encoder = RefSensorCNN(25, d)
        self.state_projector = ref_projector(d)
        self.logit_scale = nn.Parameter(torch.tensor(LOGIT_SCALE_INIT))

    def embed(self, pixels, state, action):
        """pixels (B, 3, H, W) in [0, 1]; state (B, T, 25), action (B, T, 2) normalised.
        Returns locomotion (state_emb), scene (av_emb), vision feature (vf)."""
        vf = l2(self.vision_encoder(pixels))
        v = l2(self.vision_projector(vf))
        if self.use_action:
            a = l2(self.action_projector(l2(self.action_encoder(action))))
        else:
            a = torch.zeros_like(v)
        scene = l2(self.action_vision_cmb(torch.cat([v, a], dim=1)))
        loc = l2(self.state_projector(l2(self.state_encoder(state))))
        return loc, scene, vf


def ref_preprocess(images_u8, state, action):
    """Their pretrain() input handling on stored triplets: u8 (B, H, W, 3) → [0, 1] floats;
    the 27 channels (action first) normalised per sample and channel over time."""
    pixels = images_u8.permute(0, 3, 1, 2).float() / 255.0
    s = torch.cat([action, state], dim=2)
    std, mean = torch.std_mean(s, dim=1, keepdim=True, unbiased=True)
    s = (s - mean) / torch.max(std, torch.ones_like(std))
    return pixels, s[:, :, 2:], s[:, :, :2]


class Block(nn.Module):
    def __init__(self, c_in, c_out, k):
        super().__init__()
        self.net = nn.Sequential(nn.Conv1d(c_in, c_out, k, dilation=2, bias=False), nn.MaxPool1d(3))

    def forward(self, x):
        return self.net(x)


class Imu2clipEncoder(nn.Module):
    def __init__(self, c_in, d=128, width=32):
        super().__init__()
        self.net = nn.Sequential(
            nn.GroupNorm(c_in, c_in),
            Block(c_in, width, 10),
            Block(width, width, 5),
            Block(width, width, 5),
            nn.GroupNorm(4, width),
            nn.GRU(input_size=width, hidden_size=d, batch_first=True),
        )

    def forward(self, x):
        x = left_pad(x).transpose(1, 2)
        for layer in list(self.net)[:5]:
            x = layer(x)
        _, h = self.net[5](x.transpose(1, 2))
        return h[-1]


def mlp2(d_in, d_hidden, d_out):
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Paper(nn.Module):
    def __init__(self, d=128, swin_cfg=None, use_action=True):
        super().__init__()
        self.use_action = use_action
        self.vision = swin_backbone(swin_cfg)
        c = swin_out_dim(swin_cfg)
        self.vision.head = mlp2(c, c, d)
        self.state_encoder = Imu2clipEncoder(25, d)
        self.action_encoder = Imu2clipEncoder(2, d)
        self.vision_projector = mlp2(d, d, d)
        self.action_projector = mlp2(d, d, d)
        self.state_projector = mlp2(d, d, d)
        self.fusion = mlp2(2 * d, 2 * d, d)
        self.logit_scale = nn.Parameter(torch.tensor(LOGIT_SCALE_INIT))

    def embed(self, images_u8, state, action):
        x = images_u8.permute(0, 3, 1, 2).float() / 255.0
        mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        vf = self.vision((x - mean) / std)
        v = self.vision_projector(vf)
        a = self.action_projector(self.action_encoder(action))
        if not self.use_action:
            a = torch.zeros_like(a)
        scene = l2(self.fusion(torch.cat([v, a], dim=1)))
        loc = l2(self.state_projector(self.state_encoder(state)))
        return loc, scene, l2(vf)


def info_nce(loc, scene, logit_scale):
    logits = loc @ scene.t() * logit_scale.exp()
    labels = torch.arange(len(loc))
    return (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels)) / 2


# ---------------------------------------------------------------------------------------------
# Informer (Zhou et al., AAAI 2021), as the MCRL4OR authors ship Informer2020 (github
# 1uciusy/CLIP4OR, branch MCRL4OR, Informer2020/models/): the reference of
# dynamics/src/informer.rs. Written here from what that code computes; module and parameter
# names are theirs, so their state dict loads strictly into this and into ours.
#
# - DataEmbedding: value_embedding.tokenConv (Conv1d k3, circular padding) over (B, C, L),
#   plus position_embedding.pe, the fixed sin/cos table (a buffer, max_len rows), then
#   dropout. temporal_embedding.seq_embed (Embedding(160, d)) exists and is not used
#   (max_len and its 160 rows are arguments here only so that fixtures stay small).
# - ProbAttention: M(q, K) = max over the sampled keys of q·k − (sum over them)/L_K, with
#   factor·ceil(ln L_K) keys sampled per query (one (L_Q, U) index table shared by batch and
#   heads); the top factor·ceil(ln L_Q) queries get softmax(q·Kᵀ/√E)·V (masked: keys after the
#   query excluded), the others the mean of V or, masked, the cumulative sum of V. `samples`
#   replaces torch.randint with a given index table; `last_samples` keeps the one used.
# - FullAttention: softmax(q·Kᵀ/√E), causal when masked, dropout, ·V.
# - AttentionLayer: projections to n_heads·(d // n_heads); `mix` views the (B, H, L, D) context
#   as (B, L, H·D).
# - EncoderLayer / DecoderLayer: residual + LayerNorm after attention(s), kernel-1 conv
#   feed-forward with GELU or ReLU, residual + LayerNorm; ConvLayer (distilling): Conv1d k3
#   circular, BatchNorm1d, ELU, MaxPool1d(3, 2, 1). Encoder: layer, distil, ..., layer,
#   LayerNorm; Decoder: layers, LayerNorm; projection Linear(d, c_out); the output is the last
#   pred_len steps.
# - pretrain_sensor_map / pretrain_vision_map: (1, seq_len, 1) scales; a frozen feature
#   (B, d) times the scale is added to the embedded encoder tokens.
# ---------------------------------------------------------------------------------------------


class PositionalEmbedding(nn.Module):
    def __init__(self, d_model, max_len=5000):
        super().__init__()
        pos = torch.arange(max_len, dtype=torch.float32)[:, None]
        freq = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
        table = torch.zeros(max_len, d_model)
        table[:, 0::2] = torch.sin(pos * freq)
        table[:, 1::2] = torch.cos(pos * freq)
        self.register_buffer("pe", table[None])

    def forward(self, x):
        return self.pe[:, : x.shape[1]]


class TokenEmbedding(nn.Module):
    def __init__(self, c_in, d_model):
        super().__init__()
        self.tokenConv = nn.Conv1d(c_in, d_model, 3, padding=1, padding_mode="circular")
        nn.init.kaiming_normal_(self.tokenConv.weight, mode="fan_in", nonlinearity="leaky_relu")

    def forward(self, x):
        return self.tokenConv(x.transpose(1, 2)).transpose(1, 2)


class UnixEmbedding(nn.Module):
    def __init__(self, d_model, rows):
        super().__init__()
        self.seq_embed = nn.Embedding(rows, d_model)


class DataEmbedding(nn.Module):
    def __init__(self, c_in, d_model, dropout=0.0, max_len=5000, temporal_size=160):
        super().__init__()
        self.value_embedding = TokenEmbedding(c_in, d_model)
        self.position_embedding = PositionalEmbedding(d_model, max_len)
        self.temporal_embedding = UnixEmbedding(d_model, temporal_size)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x):
        return self.dropout(self.value_embedding(x) + self.position_embedding(x))


def sparse_count(factor, n):
    return min(factor * int(math.ceil(math.log(n))), n)


class ProbAttention(nn.Module):
    def __init__(self, masked, factor):
        super().__init__()
        self.masked = masked
        self.factor = factor
        self.samples = None
        self.last_samples = None

    def forward(self, q, k, v):
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, H, L, E)
        b, h, lq, e = q.shape
        lk = k.shape[2]
        n_keys, n_top = sparse_count(self.factor, lk), sparse_count(self.factor, lq)
        idx = self.samples if self.samples is not None else torch.randint(lk, (lq, n_keys))
        self.last_samples = idx
        picked = k[:, :, idx, :]  # (B, H, L_Q, U, E): the sampled keys of each query
        qk = torch.einsum("bhqe,bhque->bhqu", q, picked)
        sparsity = qk.max(-1).values - qk.sum(-1) / lk
        top = sparsity.topk(n_top, dim=-1, sorted=False).indices  # (B, H, u)
        bi = torch.arange(b)[:, None, None]
        hi = torch.arange(h)[None, :, None]
        scores = q[bi, hi, top] @ k.transpose(-2, -1) / math.sqrt(e)
        if self.masked:
            later = torch.arange(lk)[None, None, None, :] > top[..., None]
            scores = scores.masked_fill(later, float("-inf"))
            context = v.cumsum(dim=-2)
        else:
            context = v.mean(dim=-2, keepdim=True).expand(b, h, lq, v.shape[-1]).clone()
        context[bi, hi, top] = torch.softmax(scores, dim=-1) @ v
        return context.transpose(1, 2)  # (B, L_Q, H, D)


class FullAttention(nn.Module):
    def __init__(self, masked, dropout=0.0):
        super().__init__()
        self.masked = masked
        self.dropout = nn.Dropout(dropout)

    def forward(self, q, k, v):
        e = q.shape[-1]
        scores = torch.einsum("blhe,bshe->bhls", q, k)
        if self.masked:
            n = q.shape[1]
            scores = scores.masked_fill(torch.ones(n, n, dtype=torch.bool).triu(1), float("-inf"))
        a = self.dropout(torch.softmax(scores / math.sqrt(e), dim=-1))
        return torch.einsum("bhls,bshd->blhd", a, v)


class AttentionLayer(nn.Module):
    def __init__(self, inner, d_model, n_heads, mix=False):
        super().__init__()
        width = (d_model // n_heads) * n_heads
        self.inner_attention = inner
        self.query_projection = nn.Linear(d_model, width)
        self.key_projection = nn.Linear(d_model, width)
        self.value_projection = nn.Linear(d_model, width)
        self.out_projection = nn.Linear(width, d_model)
        self.n_heads = n_heads
        self.mix = mix

    def forward(self, xq, xkv):
        b, l, _ = xq.shape
        s = xkv.shape[1]
        split = lambda t, n: t.view(b, n, self.n_heads, -1)  # noqa: E731
        out = self.inner_attention(split(self.query_projection(xq), l),
                                   split(self.key_projection(xkv), s),
                                   split(self.value_projection(xkv), s))
        if self.mix:
            out = out.transpose(1, 2).contiguous()
        return self.out_projection(out.contiguous().view(b, l, -1))


def _act(name):
    return F.gelu if name == "gelu" else F.relu


class ConvLayer(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.downConv = nn.Conv1d(d, d, 3, padding=1, padding_mode="circular")
        self.norm = nn.BatchNorm1d(d)
        self.activation = nn.ELU()
        self.maxPool = nn.MaxPool1d(3, stride=2, padding=1)

    def forward(self, x):
        y = self.activation(self.norm(self.downConv(x.transpose(1, 2))))
        return self.maxPool(y).transpose(1, 2)


class EncoderLayer(nn.Module):
    def __init__(self, attention, d_model, d_ff, dropout, activation):
        super().__init__()
        self.attention = attention
        self.conv1 = nn.Conv1d(d_model, d_ff, 1)
        self.conv2 = nn.Conv1d(d_ff, d_model, 1)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)
        self.act = _act(activation)

    def forward(self, x):
        x = self.norm1(x + self.dropout(self.attention(x, x)))
        y = self.dropout(self.act(self.conv1(x.transpose(1, 2))))
        y = self.dropout(self.conv2(y).transpose(1, 2))
        return self.norm2(x + y)


class Encoder(nn.Module):
    def __init__(self, layers, convs, d_model):
        super().__init__()
        self.attn_layers = nn.ModuleList(layers)
        self.conv_layers = nn.ModuleList(convs) if convs is not None else None
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x):
        convs = list(self.conv_layers) if self.conv_layers is not None else []
        for i, layer in enumerate(self.attn_layers):
            x = layer(x)
            if i < len(convs):
                x = convs[i](x)
        return self.norm(x)


class DecoderLayer(nn.Module):
    def __init__(self, self_attention, cross_attention, d_model, d_ff, dropout, activation):
        super().__init__()
        self.self_attention = self_attention
        self.cross_attention = cross_attention
        self.conv1 = nn.Conv1d(d_model, d_ff, 1)
        self.conv2 = nn.Conv1d(d_ff, d_model, 1)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)
        self.act = _act(activation)

    def forward(self, x, cross):
        x = self.norm1(x + self.dropout(self.self_attention(x, x)))
        x = self.norm2(x + self.dropout(self.cross_attention(x, cross)))
        y = self.dropout(self.act(self.conv1(x.transpose(1, 2))))
        y = self.dropout(self.conv2(y).transpose(1, 2))
        return self.norm3(x + y)


class Decoder(nn.Module):
    def __init__(self, layers, d_model):
        super().__init__()
        self.layers = nn.ModuleList(layers)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x, cross):
        for layer in self.layers:
            x = layer(x, cross)
        return self.norm(x)


class Informer(nn.Module):
    """Informer2020's constructor arguments; the authors' values are exp.py's (factor=4,
    d_model=128, n_heads=9, d_ff=128, dropout=0.0, label_len=0) over model.py's defaults."""

    def __init__(self, enc_in, dec_in, c_out, seq_len, label_len, out_len, factor=5, d_model=512,
                 n_heads=8, e_layers=3, d_layers=2, d_ff=512, dropout=0.0, attn="prob",
                 activation="gelu", distil=True, mix=True, max_len=5000, temporal_size=160):
        super().__init__()
        self.pred_len = out_len
        self.enc_embedding = DataEmbedding(enc_in, d_model, dropout, max_len, temporal_size)
        self.dec_embedding = DataEmbedding(dec_in, d_model, dropout, max_len, temporal_size)

        def self_attn(masked):
            return ProbAttention(masked, factor) if attn == "prob" else FullAttention(masked, dropout)

        self.encoder = Encoder(
            [EncoderLayer(AttentionLayer(self_attn(False), d_model, n_heads), d_model, d_ff, dropout, activation)
             for _ in range(e_layers)],
            [ConvLayer(d_model) for _ in range(e_layers - 1)] if distil else None,
            d_model)
        self.decoder = Decoder(
            [DecoderLayer(AttentionLayer(self_attn(True), d_model, n_heads, mix=mix),
                          AttentionLayer(FullAttention(False, dropout), d_model, n_heads),
                          d_model, d_ff, dropout, activation)
             for _ in range(d_layers)],
            d_model)
        self.projection = nn.Linear(d_model, c_out)
        self.pretrain_vision_map = nn.Parameter(torch.randn(1, seq_len, 1) / seq_len ** 0.5)
        self.pretrain_sensor_map = nn.Parameter(torch.randn(1, seq_len, 1) / seq_len ** 0.5)

    def forward(self, x_enc, x_dec, pretrain_sensor=None):
        enc = self.enc_embedding(x_enc)
        if pretrain_sensor is not None:
            enc = enc + pretrain_sensor[:, None, :] * self.pretrain_sensor_map
        enc = self.encoder(enc)
        y = self.projection(self.decoder(self.dec_embedding(x_dec), enc))
        return y[:, -self.pred_len:, :]
