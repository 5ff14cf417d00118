"""A third-person camera of the simulated lab (arm, table, mugs, distractors) for snapshots and videos.

It is a second PyBullet camera, independent of the calibrated ``SimCamera`` the policy sees: a fixed
pose beside the table, a vertical field of view and TinyRenderer (CPU), so it works headless. Rendering
costs grow with the pixel count; the demo renders it at the overlay's panel size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OverviewView:
    """Pose and lens of the overview camera (base frame, metres; field of view in degrees)."""

    eye: tuple = (0.8, -1.15, 0.85)
    target: tuple = (0.0, -0.32, 0.22)
    up: tuple = (0.0, 0.0, 1.0)
    fov_deg: float = 46.0
    near_m: float = 0.05
    far_m: float = 6.0


def overview_image(scene, size: tuple[int, int], view: OverviewView | None = None) -> np.ndarray:
    """A third-person view (H, W, 3) uint8 BGR of ``scene`` (a ``SimScene``) at ``size`` = (W, H) px."""
    v = view or OverviewView()
    p, c = scene.p, scene.client
    W, H = int(size[0]), int(size[1])
    vm = p.computeViewMatrix(list(v.eye), list(v.target), list(v.up), physicsClientId=c)
    pm = p.computeProjectionMatrixFOV(v.fov_deg, W / H, v.near_m, v.far_m, physicsClientId=c)
    _, _, rgba, _, _ = p.getCameraImage(
        W, H, vm, pm, renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=c
    )
    return np.ascontiguousarray(np.asarray(rgba, np.uint8).reshape(H, W, 4)[:, :, 2::-1])
