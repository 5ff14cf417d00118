"""The LyRN grid network (paper Fig. 1): ResNet18 -> FPN over conv3..conv5 -> joint angles tiled over
the grid -> two 1x1 branches (IoC score; cLf value V and control u).

Shapes use B = batch, S = output grid (``preset.grid``), C = ``preset.fpn_channels``,
H = ``preset.head_hidden``.

- Input image (B, 3, S_in, S_in) float32 RGB in [0, 1]; ImageNet mean/std normalisation is inside.
- Backbone parameter names and (at full width) shapes are those of torchvision's ``resnet18``
  (``backbone.conv1``, ``backbone.bn1``, ``backbone.layer1..4`` of BasicBlocks), so a local ImageNet
  state dict loads with ``load_pretrained_backbone``. Nothing is ever downloaded.
- FPN: lateral 1x1 convs to C, top-down nearest x2 upsample-and-add, each level brought to the S x S
  grid by an integer average pool (down) or integer nearest upsample (up), summed and fused by a 3x3 conv.
- Joint encoding: ``[sin q, cos q]`` (12 values, continuous over the joint's full turn).
- Tiling q over the grid and concatenating it with the features before a 1x1 conv equals adding
  ``W_q enc(q)`` to the 1x1 conv of the features, because q is constant over the grid. The head does
  the latter (``embed`` + ``head_embedded``), so the Siamese pass of the loss re-evaluates only the
  small head at the perturbed joint angles on the same features and the same embedding.
  CoordConv (normalised x, y of each cell centre in [-1, 1]) is handled the same way.
- Kinematic head (``preset.kinematic_head``, the edge preset): the joint embedding is a 2-layer MLP
  of ``lyrn_train.kinematic_layer.kinematic_features`` ([sin q, cos q], TCP position and rotation from
  the UR5's DH chain), and the 6 control outputs are a base-frame TCP twist ``w = (omega; v)`` that a
  fixed layer maps to joint velocities, ``u = M(q) w`` with ``M`` the damped pseudo-inverse of the TCP
  Jacobian. The graph still takes (image, q) and returns (ioc, V, u); it only no longer has to learn
  forward kinematics and the Jacobian's inverse from data.
- Only ONNX-friendly ops: conv, batch norm, relu, max/avg pool, nearest resize, add, sigmoid; the kinematic
  head adds sin, cos, matmul, slice, concat and casts to float64 and back.
"""

from __future__ import annotations

import os

import torch
import torch.nn.functional as F
from torch import nn

from lyrn_runtime.atomic import atomic_path
from lyrn_train.kinematic_layer import KIN_FEATURE_DIM, kinematic_features
from lyrn_train.presets import Preset

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
Q_ENCODING_DIM = 12  # [sin q, cos q]
CHECKPOINT_FORMAT = 1


# ----------------------------------------------------------------------------- backbone (ResNet18)
class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock (same parameter names)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + identity)


def _layer(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(BasicBlock(c_in, c_out, stride), BasicBlock(c_out, c_out, 1))


class ResNet18(nn.Module):
    """ResNet18 without its classifier; ``widths`` = channels of conv2..conv5 (64, 128, 256, 512 full)."""

    def __init__(self, widths: tuple):
        super().__init__()
        w = tuple(int(v) for v in widths)
        self.conv1 = nn.Conv2d(3, w[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w[0])
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = _layer(w[0], w[0], 1)
        self.layer2 = _layer(w[0], w[1], 2)
        self.layer3 = _layer(w[1], w[2], 2)
        self.layer4 = _layer(w[2], w[3], 2)

    def stem(self, x):  # (B, 3, S_in, S_in) normalised -> conv2 (B, w0, S_in/4, S_in/4)
        return self.layer1(self.maxpool(F.relu(self.bn1(self.conv1(x)))))

    def pyramid(self, c2):  # conv2 -> conv3..conv5
        c3 = self.layer2(c2)  # (B, w1, S_in/8, S_in/8)
        c4 = self.layer3(c3)  # (B, w2, S_in/16, S_in/16)
        c5 = self.layer4(c4)  # (B, w3, S_in/32, S_in/32)
        return c3, c4, c5

    def forward(self, x):  # (B, 3, S_in, S_in) normalised
        return self.pyramid(self.stem(x))


# ----------------------------------------------------------------------------- FPN
def _to_grid(x: torch.Tensor, level_stride: int, out_stride: int) -> torch.Tensor:
    """Bring a level of stride ``level_stride`` to the output stride by an integer pool or upsample."""
    if level_stride < out_stride:
        k = out_stride // level_stride
        return F.avg_pool2d(x, kernel_size=k, stride=k)
    if level_stride > out_stride:
        return F.interpolate(x, scale_factor=level_stride // out_stride, mode="nearest")
    return x


class FPN(nn.Module):
    """Lateral 1x1 to C, top-down nearest x2 upsample-and-add, levels to the grid, summed, 3x3 fuse."""

    def __init__(self, in_widths: tuple, channels: int, out_stride: int):
        super().__init__()
        self.out_stride = out_stride
        self.lateral = nn.ModuleList(nn.Conv2d(c, channels, 1) for c in in_widths)
        self.fuse = nn.Sequential(
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, c3, c4, c5):
        p5 = self.lateral[2](c5)  # (B, C, S_in/32, S_in/32)
        p4 = self.lateral[1](c4) + F.interpolate(p5, scale_factor=2, mode="nearest")
        p3 = self.lateral[0](c3) + F.interpolate(p4, scale_factor=2, mode="nearest")
        s = self.out_stride
        x = _to_grid(p3, 8, s) + _to_grid(p4, 16, s) + _to_grid(p5, 32, s)  # (B, C, S, S)
        return self.fuse(x)


class IocTower(nn.Module):
    """The ``tower`` IoC head's own image features (``Preset.ioc_tower_widths``): ResNet layers 2-4 on the
    shared stem's conv2 output, an FPN to the grid. (B, w0, S_in/4, S_in/4) -> (B, C_t, S, S)."""

    def __init__(self, c_in: int, widths: tuple, out_stride: int):
        super().__init__()
        a, b, c, channels = widths
        self.layer2 = _layer(c_in, a, 2)
        self.layer3 = _layer(a, b, 2)
        self.layer4 = _layer(b, c, 2)
        self.fpn = FPN((a, b, c), channels, out_stride)

    def forward(self, c2):
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        return self.fpn(c3, c4, self.layer4(c4))


# ----------------------------------------------------------------------------- the network
def encode_q(q: torch.Tensor) -> torch.Tensor:
    """(B, 6) rad -> (B, 12) ``[sin q, cos q]``."""
    return torch.cat([torch.sin(q), torch.cos(q)], dim=1)


def cell_coords(S: int) -> torch.Tensor:
    """(1, 2, S, S): normalised x (columns) and y (rows) of each cell centre, in [-1, 1]."""
    t = (torch.arange(S, dtype=torch.float32) + 0.5) / S * 2.0 - 1.0
    y, x = torch.meshgrid(t, t, indexing="ij")
    return torch.stack([x, y])[None]


class LyrnNet(nn.Module):
    #: the submodules that make up the IoC head (those a model has): what ``--trainable ioc`` trains and
    #: what an init with another IoC head kind leaves fresh
    IOC_MODULES = ("ioc_branch", "ioc_tower")

    def __init__(self, preset: Preset):
        super().__init__()
        self.preset = preset
        C, H, S = preset.fpn_channels, preset.head_hidden, preset.grid
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.backbone = ResNet18(preset.widths)
        self.fpn = FPN(tuple(preset.widths[1:]), C, preset.stride)
        # first head layer, split: features part, joint part (tiled q), CoordConv part
        self.embed_feat = nn.Conv2d(C, H, 1)
        if preset.kinematic_head:
            self.embed_kin = nn.Sequential(
                nn.Linear(KIN_FEATURE_DIM, H), nn.ReLU(inplace=True), nn.Linear(H, H, bias=False)
            )
        else:
            self.embed_q = nn.Linear(Q_ENCODING_DIM, H, bias=False)
        if preset.coordconv:
            self.register_buffer("coords", cell_coords(S), persistent=False)
            self.embed_coord = nn.Conv2d(2, H, 1, bias=False)
        self.trunk = nn.Sequential(nn.Conv2d(H, H, 1), nn.ReLU(inplace=True))
        if preset.ioc_head == "tower":  # image features of its own on the shared stem, see Preset.ioc_head
            self.ioc_tower = IocTower(int(preset.widths[0]), preset.ioc_tower_widths, preset.stride)
            c_t = preset.ioc_tower_widths[3]
            self.ioc_branch = nn.Sequential(nn.Conv2d(c_t, H // 2, 3, 1, 1), nn.ReLU(inplace=True),
                                            nn.Conv2d(H // 2, 1, 1))
        elif preset.ioc_head == "conv":  # on the embedding (before the joint angles), see Preset.ioc_head
            self.ioc_branch = nn.Sequential(nn.Conv2d(H, H // 2, 3, 1, 1), nn.ReLU(inplace=True),
                                            nn.Conv2d(H // 2, 1, 1))
        else:
            self.ioc_branch = nn.Conv2d(H, 1, 1)
        self.reg_branch = nn.Sequential(nn.Conv2d(H, H, 1), nn.ReLU(inplace=True), nn.Conv2d(H, 7, 1))

    def features(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, S_in, S_in) RGB in [0, 1] -> fused pyramid features (B, C, S, S)."""
        x = (image - self.mean) / self.std
        return self.fpn(*self.backbone(x))

    def ioc_head_modules(self) -> list:
        """The IoC head's submodules this model has (``IOC_MODULES``)."""
        return [getattr(self, n) for n in self.IOC_MODULES if hasattr(self, n)]

    def image_path(self, image: torch.Tensor):
        """(B, 3, S_in, S_in) RGB in [0, 1] -> (the embedding (B, H, S, S), the ``tower`` head's IoC
        (B, S, S) in (0, 1), or None for the heads that read the embedding): everything that does not
        depend on the joint angles."""
        x = (image - self.mean) / self.std
        c2 = self.backbone.stem(x)
        emb = self.embed(self.fpn(*self.backbone.pyramid(c2)))
        if self.preset.ioc_head != "tower":
            return emb, None
        return emb, self.tower_ioc(c2)

    def tower_ioc(self, c2: torch.Tensor) -> torch.Tensor:
        """The ``tower`` head: the stem's conv2 output (B, w0, S_in/4, S_in/4) -> IoC (B, S, S) in (0, 1)."""
        return torch.sigmoid(self.ioc_branch(self.ioc_tower(c2)))[:, 0]

    def ioc_only(self, image: torch.Tensor) -> torch.Tensor | None:
        """The IoC (B, S, S) of a ``conv`` or ``tower`` head, with the weights it does not own run without
        gradients (an IoC-only fine-tune); None for the ``linear`` head, which reads the joint angles."""
        if self.preset.ioc_head == "linear":
            return None
        x = (image - self.mean) / self.std
        if self.preset.ioc_head == "tower":
            with torch.no_grad():
                c2 = self.backbone.stem(x)
            return self.tower_ioc(c2)
        with torch.no_grad():
            emb = self.embed(self.fpn(*self.backbone(x)))
        return torch.sigmoid(self.ioc_branch(emb))[:, 0]

    def embed(self, feats: torch.Tensor) -> torch.Tensor:
        """The joint-independent part of the first head layer: (B, C, S, S) -> (B, H, S, S)."""
        e = self.embed_feat(feats)
        if self.preset.coordconv:
            e = e + self.embed_coord(self.coords)  # (1, H, S, S) broadcast over the batch
        return e

    def head_embedded(self, emb: torch.Tensor, q: torch.Tensor, with_u: bool = True,
                      ioc: torch.Tensor | None = None):
        """(B, H, S, S), (B, 6) rad -> ioc (B, S, S) in (0, 1), V (B, S, S), u (B, S, S, 6).
        ``with_u=False`` (V-only passes, the Siamese branch) may return u as None. ``ioc``: the
        ``tower`` head's score from ``image_path``, returned as is (None with that head: ioc is None)."""
        if self.preset.kinematic_head:
            feats, M = kinematic_features(q, with_pinv=with_u)  # (B, 24), (B, 6, 6) or None
            e_q = self.embed_kin(feats)
        else:
            e_q = self.embed_q(encode_q(q))
        x = F.relu(emb + e_q[:, :, None, None])  # tiled q: (B, H, 1, 1) broadcast
        x = self.trunk(x)  # (B, H, S, S)
        if self.preset.ioc_head != "tower":
            ioc_in = emb if self.preset.ioc_head == "conv" else x
            ioc = torch.sigmoid(self.ioc_branch(ioc_in))[:, 0]  # (B, S, S)
        reg = self.reg_branch(x).permute(0, 2, 3, 1)  # (B, S, S, 7)
        if not self.preset.kinematic_head:
            return ioc, reg[..., 0], reg[..., 1:]
        if M is None:
            return ioc, reg[..., 0], None
        w = reg[..., 1:]  # (B, S, S, 6) base-frame TCP twist (omega; v) per cell
        u = (w.flatten(1, 2) @ M.transpose(1, 2)).reshape(w.shape)  # u = M w
        return ioc, reg[..., 0], u

    def head(self, feats: torch.Tensor, q: torch.Tensor):
        """(B, C, S, S), (B, 6) -> (ioc, V, u), see ``head_embedded`` (ioc None with the ``tower`` head)."""
        return self.head_embedded(self.embed(feats), q)

    def forward(self, image: torch.Tensor, q: torch.Tensor):
        emb, ioc = self.image_path(image)
        return self.head_embedded(emb, q, ioc=ioc)


# ----------------------------------------------------------------------------- weights and checkpoints
def load_pretrained_backbone(model: LyrnNet, path: str | os.PathLike) -> dict:
    """Load a local torchvision resnet18 state dict into ``model.backbone`` (``strict=False``).

    Keys whose shapes differ (a narrower preset) are skipped. Returns ``{"loaded", "missing",
    "unexpected", "shape_mismatch"}`` key lists so the caller can report them.
    """
    sd = torch.load(path, map_location="cpu", weights_only=True)
    for wrapper in ("state_dict", "model"):
        if isinstance(sd, dict) and wrapper in sd and isinstance(sd[wrapper], dict):
            sd = sd[wrapper]
    own = model.backbone.state_dict()
    mismatch = [k for k, v in sd.items() if k in own and tuple(v.shape) != tuple(own[k].shape)]
    usable = {k: v for k, v in sd.items() if k not in mismatch}
    res = model.backbone.load_state_dict(usable, strict=False)
    loaded = [k for k in usable if k in own]
    return {
        "loaded": loaded,
        "missing": sorted(set(res.missing_keys) | set(mismatch)),
        "unexpected": list(res.unexpected_keys),
        "shape_mismatch": mismatch,
    }


def preset_from_dict(d: dict) -> Preset:
    d = dict(d)
    d["widths"] = tuple(d["widths"])
    return Preset(**d)


def save_checkpoint(path: str | os.PathLike, ckpt: dict) -> None:
    """``torch.save`` through ``lyrn_runtime.atomic.atomic_path`` (temporary file, fsync, mode 0644,
    rename). ``lyrn_train.train.load_model`` reads it back."""
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)
