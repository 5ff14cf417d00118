"""The pose network's per-cell targets from the control points (``lyrn_runtime.pose_points``), and the
control points under the training augmentation's image affine.

Each mug is assigned to the cells around its projected centroid (Tekin et al.: the cell holding the
centroid predicts the object): the confidence target is ``exp(-d^2 / (2 sigma^2))`` with d the distance
in cells from the cell centre to the centroid (the maximum over mugs), and every cell within
``radius`` cells (Chebyshev, from the centroid's cell) regresses that mug's 9 points, so that the runtime
can average the neighbours' predictions. Pixels are network-input pixels with pixel i spanning [i, i+1)
(``CropResize.full_to_input``'s convention); cv2's affines index pixel centres at integers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CENTROID = 8  # index of the centroid among the 9 control points


@dataclass(frozen=True)
class PoseTargetConfig:
    sigma: float = 0.8  # cells, the confidence target's width
    radius: int = 1  # cells around the centroid's cell that regress the points (1: a 3x3 block)


def pose_targets(
    keypoints: np.ndarray, input_size: int, grid: int, cfg: PoseTargetConfig = PoseTargetConfig()
):
    """keypoints (B, K, 9, 2) input px (NaN rows: no instance) -> conf (B, S, S) float32 in [0, 1],
    offsets (B, S, S, 9, 2) float32 in cells from each cell centre, mask (B, S, S) bool (cells that
    regress points). Where two mugs claim a cell, the one whose centroid is nearer wins."""
    kp = np.asarray(keypoints, np.float64)
    B, K = kp.shape[:2]
    S, cs = grid, input_size / grid
    centre = (np.arange(S) + 0.5) * cs
    cx, cy = np.meshgrid(centre, centre)  # (S, S): x along columns, y along rows
    conf = np.zeros((B, S, S), np.float32)
    offsets = np.zeros((B, S, S, kp.shape[2], 2), np.float32)
    mask = np.zeros((B, S, S), bool)
    best = np.full((B, S, S), np.inf)
    for b in range(B):
        for k in range(K):
            if not np.all(np.isfinite(kp[b, k])):
                continue
            c = kp[b, k, CENTROID]
            d2 = ((cx - c[0]) ** 2 + (cy - c[1]) ** 2) / cs**2
            conf[b] = np.maximum(conf[b], np.exp(-d2 / (2 * cfg.sigma**2)))
            col, row = np.floor(c / cs).astype(int)
            rows = np.arange(S)[:, None]
            cols = np.arange(S)[None, :]
            near = (np.abs(rows - row) <= cfg.radius) & (np.abs(cols - col) <= cfg.radius) & (d2 < best[b])
            best[b][near] = d2[near]
            mask[b] |= near
            off = (kp[b, k][None, None] - np.stack([cx, cy], -1)[:, :, None, :]) / cs  # (S, S, 9, 2)
            offsets[b][near] = off[near]
    return conf, offsets, mask


def warp_keypoints(keypoints: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """keypoints (B, K, 9, 2) input px, affine (B, 2, 3) (``augment.random_affine``, cv2's pixel-centre
    convention) -> the points of the warped images (NaN stays NaN)."""
    kp = np.asarray(keypoints, np.float64) - 0.5
    A = np.asarray(affine, np.float64)
    out = np.einsum("bij,bkpj->bkpi", A[:, :, :2], kp) + A[:, None, None, :, 2]
    return (out + 0.5).astype(np.float32)
