"""The pose network's outputs to mug detections (Tekin et al.): every cell whose confidence is a 3x3 local
maximum above the threshold is a mug; its 9 control points are the confidence-weighted mean of the
predictions of the cells of its 3x3 block (the cells trained to predict the same mug, ``lyrn_train.
pose_targets``). Shapes: ``conf`` (S, S), ``keypoints`` (S, S, 9, 2) network-input px."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CONF_THRESHOLD = 0.5  #: a cell is a mug's centre above this confidence (written into the pose model)


@dataclass(frozen=True)
class Detection:
    score: float  # the peak cell's confidence
    cell: tuple  # (row, col) of the peak
    keypoints: np.ndarray  # (9, 2) input px


def block_mean(conf: np.ndarray, keypoints: np.ndarray, row: int, col: int) -> np.ndarray:
    """(9, 2): the confidence-weighted mean of the 3x3 block's predictions around cell (row, col)."""
    S = conf.shape[0]
    r0, r1, c0, c1 = max(row - 1, 0), min(row + 2, S), max(col - 1, 0), min(col + 2, S)
    w = conf[r0:r1, c0:c1].astype(np.float64) + 1e-9
    kp = keypoints[r0:r1, c0:c1].astype(np.float64)
    return (kp * w[..., None, None]).sum((0, 1)) / w.sum()


def average_keypoints(conf: np.ndarray, keypoints: np.ndarray, centroid_px, input_size: int) -> np.ndarray:
    """(9, 2) of the block around the cell holding ``centroid_px`` (x, y) (the ground truth's: validation
    error without the detection step)."""
    S = conf.shape[0]
    cs = input_size / S
    col, row = (int(np.clip(np.floor(v / cs), 0, S - 1)) for v in centroid_px)
    return block_mean(conf, keypoints, row, col)


def detect(conf: np.ndarray, keypoints: np.ndarray, threshold: float = CONF_THRESHOLD) -> list[Detection]:
    """The detections of one image, highest score first."""
    c = np.asarray(conf, np.float64)
    if c.ndim != 2 or keypoints.shape[:2] != c.shape or not np.all(np.isfinite(c)):
        return []
    S = c.shape[0]
    pad = np.pad(c, 1, constant_values=-np.inf)
    neigh = np.max(
        [pad[1 + dr : 1 + dr + S, 1 + dc : 1 + dc + S] for dr in (-1, 0, 1) for dc in (-1, 0, 1)], axis=0
    )
    peaks = np.argwhere((c >= neigh) & (c > threshold))
    out = []
    for r, col in peaks:
        kp = block_mean(c, keypoints, int(r), int(col))
        if np.all(np.isfinite(kp)):
            out.append(Detection(float(c[r, col]), (int(r), int(col)), kp))
    return sorted(out, key=lambda d: -d.score)
