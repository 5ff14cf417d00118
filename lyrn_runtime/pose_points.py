"""The pose baseline's control points (Tekin et al., paper V-A): the 8 corners of the mug body's 3D box
and its centroid, in a symmetry-canonical mug frame, their projection into the network input, and the
pose back from them (``cv2.solvePnP`` with the calibrated K).

The mug is treated as symmetric about its z axis, as the grasp and the cLf treat it (``lyapunov``'s
``MUG_SYMMETRY``): the box is the body's (``±outer_radius``, handle excluded) and its yaw is fixed by the
view, not by the handle: the canonical frame's x axis is the horizontal direction from the camera centre
to the mug axis. The control points are then a function of what the image shows, and the pose PnP
returns differs from the true one by a turn about the axis only, which moves only the handle: ADD-S
(``pose_metrics``) scores it 1.9-3.6 mm against its 12 mm threshold.

Frames: ``T_base_mug`` (4, 4) mug frame (origin at the bottom face's centre, z up) in the UR5 base
frame; ``T_base_cam`` the camera (OpenCV: z forward, y down) in the base frame; points in metres,
pixels in network-input coordinates unless named ``_full``.
"""

from __future__ import annotations

import numpy as np

from lyrn_runtime.objects import MUG, MugGeometry
from lyrn_runtime.preprocess import CropResize

N_POINTS = 9  # 8 box corners, then the centroid


def control_points_mug(mug: MugGeometry = MUG) -> np.ndarray:
    """(9, 3) m in the canonical mug frame: the body box's corners (x, y in ±outer_radius, z in {0,
    height}; x slowest, z fastest) and its centroid last."""
    r, h = mug.outer_radius, mug.height
    corners = [[x, y, z] for x in (-r, r) for y in (-r, r) for z in (0.0, h)]
    return np.array(corners + [[0.0, 0.0, h / 2.0]], float)


def canonical_T_base_mug(T_base_mug: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    """The mug pose turned about its own z axis so that its x axis is the direction from the camera
    centre to the mug axis, perpendicular to the axis (the view-canonical yaw). Same origin and z."""
    T = np.asarray(T_base_mug, float)
    z = T[:3, 2] / np.linalg.norm(T[:3, 2])
    d = T[:3, 3] - np.asarray(T_base_cam, float)[:3, 3]
    x = d - (d @ z) * z
    n = np.linalg.norm(x)
    if n < 1e-9:  # the camera on the mug axis: any yaw is canonical, keep the mug's own
        return T.copy()
    x /= n
    out = np.eye(4)
    out[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    out[:3, 3] = T[:3, 3]
    return out


def project_full(K: np.ndarray, T_base_cam: np.ndarray, X_base: np.ndarray) -> np.ndarray:
    """Pinhole projection of base-frame points (N, 3) to full-resolution pixels (N, 2); NaN rows for
    points on or behind the camera plane."""
    T_cam_base = np.linalg.inv(np.asarray(T_base_cam, float))
    Xc = np.asarray(X_base, float) @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    uvw = Xc @ np.asarray(K, float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    uv[Xc[:, 2] <= 1e-6] = np.nan
    return uv


def control_points_input(
    K: np.ndarray, T_base_cam: np.ndarray, T_base_mug: np.ndarray, cr: CropResize, mug: MugGeometry = MUG
) -> np.ndarray:
    """(9, 2) network-input pixels of the mug's control points seen by the camera ``T_base_cam`` (not
    clipped: points outside the crop keep their coordinates)."""
    T = canonical_T_base_mug(T_base_mug, T_base_cam)
    X = control_points_mug(mug) @ T[:3, :3].T + T[:3, 3]
    return cr.full_to_input(project_full(K, T_base_cam, X))


def input_intrinsics(K: np.ndarray, cr: CropResize) -> np.ndarray:
    """(3, 3) intrinsics of the network input: the full-frame K through the crop and resize."""
    x0, y0, w, h = cr.crop
    sx, sy = cr.input_size / float(w), cr.input_size / float(h)  # CropResize.full_to_input's scales
    K = np.asarray(K, float)
    return np.array([[K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] - x0) * sx],
                     [0.0, K[1, 1] * sy, (K[1, 2] - y0) * sy],
                     [0.0, 0.0, 1.0]])


def pose_from_points(
    uv_input: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray, cr: CropResize, mug: MugGeometry = MUG
) -> np.ndarray | None:
    """``T_base_mug`` (4, 4) from the 9 control points (9, 2) in network-input pixels by PnP (EPnP, then
    Levenberg-Marquardt refinement) with the input's intrinsics; None when PnP fails or puts the mug
    behind the camera. The yaw is the canonical one of the points' frame."""
    import cv2  # the runtime's image library; imported here so that ``import lyrn_runtime`` stays cheap

    uv = np.asarray(uv_input, np.float64).reshape(N_POINTS, 2)
    if not np.all(np.isfinite(uv)):
        return None
    X = control_points_mug(mug)
    Kin = input_intrinsics(K, cr)
    ok, rvec, tvec = cv2.solvePnP(X, uv, Kin, None, flags=cv2.SOLVEPNP_EPNP)
    if not ok or not np.all(np.isfinite(tvec)):
        return None
    rvec, tvec = cv2.solvePnPRefineLM(X, uv, Kin, None, rvec, tvec)
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))) or tvec[2, 0] <= 0:
        return None
    T_cam_mug = np.eye(4)
    T_cam_mug[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_cam_mug[:3, 3] = tvec[:, 0]
    return np.asarray(T_base_cam, float) @ T_cam_mug
