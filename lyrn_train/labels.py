"""Grid labels: a mug's projected 2D box and the intersection-over-cell (IoC) map (paper III-B).

The 2D box is the bounding box of the projection of the mug's 3D bounding box (8 corners, handle
included) through the camera (pinhole, the calibration's K and ``T_base_cam``), mapped through the
same crop/resize the runtime uses (``CropResize.full_to_input``) and clipped to the network input.
Grid maps are indexed ``[row, col]`` with row along image y and col along image x; cell (r, c) spans
``[c*cs, (c+1)*cs) x [r*cs, (r+1)*cs)`` input pixels with ``cs = input_size / grid``.
"""

from __future__ import annotations

import numpy as np

from lyrn_runtime.objects import MUG, MugGeometry
from lyrn_runtime.preprocess import CropResize


def project_points(K: np.ndarray, T_base_cam: np.ndarray, X_base: np.ndarray) -> np.ndarray:
    """Pinhole projection of base-frame points (N, 3) -> full-resolution pixels (N, 2)."""
    T_cam_base = np.linalg.inv(T_base_cam)
    Xc = np.asarray(X_base, float) @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    if np.any(Xc[:, 2] <= 1e-6):
        raise ValueError("a point lies behind the camera")
    uvw = Xc @ np.asarray(K, float).T
    return uvw[:, :2] / uvw[:, 2:3]


def mug_box_input(K, T_base_cam, T_base_mug, cr: CropResize, mug: MugGeometry = MUG) -> np.ndarray:
    """``(x0, y0, x1, y1)`` network-input pixels of the mug's projected 3D box, clipped to the input."""
    corners = mug.bbox_corners() @ T_base_mug[:3, :3].T + T_base_mug[:3, 3]  # (8, 3) base frame
    return points_box_input(K, T_base_cam, corners, cr)


def points_box_input(K, T_base_cam, X_base: np.ndarray, cr: CropResize) -> np.ndarray:
    """``(x0, y0, x1, y1)`` network-input pixels of the box around the projected base-frame points
    ``X_base`` (N, 3) (an object's 3D box corners), clipped to the input."""
    uv = cr.full_to_input(project_points(K, T_base_cam, X_base))
    x0, y0 = uv.min(0)
    x1, y1 = uv.max(0)
    s = cr.input_size
    return np.clip(np.array([x0, y0, x1, y1]), 0.0, s)


def box_cell_intersection(box: np.ndarray, input_size: int, grid: int) -> np.ndarray:
    """Area of ``box`` inside each cell divided by the cell area: (S, S) in [0, 1]."""
    cs = input_size / grid
    edges = np.arange(grid + 1) * cs
    ox = np.clip(np.minimum(box[2], edges[1:]) - np.maximum(box[0], edges[:-1]), 0.0, None)  # (S,) cols
    oy = np.clip(np.minimum(box[3], edges[1:]) - np.maximum(box[1], edges[:-1]), 0.0, None)  # (S,) rows
    return oy[:, None] * ox[None, :] / (cs * cs)


def ioc_and_owner(boxes: np.ndarray, input_size: int, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """``ioc`` (S, S) float32 = max over instances of each box's cell intersection; ``owner`` (S, S)
    int8 = the instance covering most of the cell, -1 where no box touches it."""
    if len(boxes) == 0:
        return np.zeros((grid, grid), np.float32), np.full((grid, grid), -1, np.int8)
    inter = np.stack([box_cell_intersection(b, input_size, grid) for b in boxes])  # (K, S, S)
    ioc = inter.max(0)
    owner = np.where(ioc > 0, inter.argmax(0), -1).astype(np.int8)
    return ioc.astype(np.float32), owner
