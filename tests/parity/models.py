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
