"""The pose baseline's network (Tekin et al.'s single-shot 6D pose, paper V-A): the LyRN preset's
backbone and feature pyramid (``network.ResNet18`` + ``network.FPN``, the same widths, so the two
networks differ in their formulation, not their capacity), then a 1x1 head per cell: a confidence that
the cell holds a mug's projected centroid and the 9 control points of that mug
(``lyrn_runtime.pose_points``) as offsets from the cell centre in cells.

Shapes: image (B, 3, S_in, S_in) float32 RGB in [0, 1] (ImageNet normalisation inside, as LyRN);
``conf`` (B, S, S) in (0, 1); ``keypoints`` (B, S, S, 9, 2) network-input pixels (x, y), decoded in the
graph so that the runtime only averages and solves PnP. No joint angles: the pose comes from the image.
"""

from __future__ import annotations

import torch
from torch import nn

from lyrn_runtime.pose_points import N_POINTS
from lyrn_train.network import FPN, IMAGENET_MEAN, IMAGENET_STD, ResNet18, cell_coords
from lyrn_train.presets import Preset


class PoseNet(nn.Module):
    def __init__(self, preset: Preset):
        super().__init__()
        self.preset = preset
        C, H, S = preset.fpn_channels, preset.head_hidden, preset.grid
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.backbone = ResNet18(preset.widths)
        self.fpn = FPN(tuple(preset.widths[1:]), C, preset.stride)
        self.register_buffer("coords", cell_coords(S), persistent=False)  # (1, 2, S, S) in [-1, 1]
        self.embed_feat = nn.Conv2d(C, H, 1)
        self.embed_coord = nn.Conv2d(2, H, 1, bias=False)
        self.trunk = nn.Sequential(nn.ReLU(inplace=True), nn.Conv2d(H, H, 1), nn.ReLU(inplace=True))
        self.conf_branch = nn.Conv2d(H, 1, 1)
        self.kp_branch = nn.Sequential(
            nn.Conv2d(H, H, 1), nn.ReLU(inplace=True), nn.Conv2d(H, 2 * N_POINTS, 1)
        )
        # cell centres in input px (1, S, S, 1, 2): the keypoint offsets are decoded against them
        cs = preset.input_size / S
        centre = (torch.arange(S, dtype=torch.float32) + 0.5) * cs
        cy, cx = torch.meshgrid(centre, centre, indexing="ij")
        self.register_buffer("centres", torch.stack([cx, cy], -1)[None, :, :, None, :], persistent=False)
        self.cell_size = float(cs)

    def raw(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(conf logits (B, S, S), keypoint offsets (B, S, S, 9, 2) in cells): what the loss sees."""
        x = (image - self.mean) / self.std
        f = self.fpn(*self.backbone(x))
        h = self.trunk(self.embed_feat(f) + self.embed_coord(self.coords))
        logits = self.conf_branch(h)[:, 0]
        B, _, S, _ = h.shape
        off = self.kp_branch(h).permute(0, 2, 3, 1).reshape(B, S, S, N_POINTS, 2)
        return logits, off

    def decode(self, logits: torch.Tensor, off: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``raw``'s outputs -> (conf (B, S, S) in (0, 1), keypoints (B, S, S, 9, 2) input px)."""
        return torch.sigmoid(logits), self.centres + off * self.cell_size

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.decode(*self.raw(image))


def init_from_lyrn(model: PoseNet, lyrn_state: dict) -> int:
    """Copy the backbone and FPN tensors of a LyRN state dict of the same preset into ``model`` (the
    pose head starts fresh); returns how many tensors were copied."""
    own = model.state_dict()
    take = {
        k: v
        for k, v in lyrn_state.items()
        if k.startswith(("backbone.", "fpn.")) and k in own and own[k].shape == v.shape
    }
    model.load_state_dict(take, strict=False)
    return len(take)
