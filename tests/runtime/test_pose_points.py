"""The pose baseline's control points (``lyrn_runtime.pose_points``) on the simulated lab camera: the
labels against an independent ``cv2.projectPoints``, the view-canonical yaw, PnP back from the points
and the network input's intrinsics."""

import cv2
import numpy as np
import pytest

from lyrn_runtime.calibration_file import load
from lyrn_runtime.objects import MUG
from lyrn_runtime.pose_points import (
    N_POINTS,
    canonical_T_base_mug,
    control_points_input,
    control_points_mug,
    input_intrinsics,
    pose_from_points,
    project_full,
)
from lyrn_runtime.preprocess import CropResize

CAL = load()
INPUT_SIZE = 416  # the paper preset's network input


def _Rz(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _table_poses(rng, n):
    """``n`` mug poses (4, 4) standing on the table in the workspace, any yaw."""
    out = []
    for _ in range(n):
        T = np.eye(4)
        T[:3, :3] = _Rz(rng.uniform(-np.pi, np.pi))
        T[:3, 3] = [rng.uniform(-0.16, 0.16), rng.uniform(-0.62, -0.38), 0.0]
        out.append(T)
    return out


def _rotation_angle(R):
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def _crop_resize(size=INPUT_SIZE):
    return CropResize(CAL.crop, CAL.image_size, size)


def test_labels_match_opencv_projection_through_the_crop(rng):
    cr = _crop_resize()
    x0, y0, w, h = CAL.crop
    T_cam_base = np.linalg.inv(CAL.T_base_cam)
    rvec, _ = cv2.Rodrigues(T_cam_base[:3, :3])
    cam = CAL.T_base_cam[:3, 3]
    for T in _table_poses(rng, 20):
        d = T[:3, 3] - cam  # canonical x by hand: the horizontal direction from the camera to the mug
        x = np.array([d[0], d[1], 0.0]) / np.hypot(d[0], d[1])
        R = np.stack([x, np.cross([0.0, 0.0, 1.0], x), [0.0, 0.0, 1.0]], 1)
        X = control_points_mug() @ R.T + T[:3, 3]
        uv, _ = cv2.projectPoints(X, rvec, T_cam_base[:3, 3], CAL.K, np.zeros(5))
        uv = uv.reshape(-1, 2)
        want = np.stack([(uv[:, 0] - x0) * INPUT_SIZE / w, (uv[:, 1] - y0) * INPUT_SIZE / h], 1)
        got = control_points_input(CAL.K, CAL.T_base_cam, T, cr)
        assert got.shape == (N_POINTS, 2)
        np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)
        mid = T[:3, :3] @ [0.0, 0.0, MUG.height / 2] + T[:3, 3]  # the axis's mid-height, any yaw
        mid_uv = cr.full_to_input(project_full(CAL.K, CAL.T_base_cam, mid[None]))[0]
        np.testing.assert_allclose(got[-1], mid_uv, atol=1e-6, rtol=0)


def test_control_points_are_the_body_box_and_its_centroid():
    X = control_points_mug()
    r, hgt = MUG.outer_radius, MUG.height
    np.testing.assert_allclose(X[:8].min(0), [-r, -r, 0.0])
    np.testing.assert_allclose(X[:8].max(0), [r, r, hgt])
    assert len({tuple(p) for p in X[:8]}) == 8
    np.testing.assert_allclose(X[8], X[:8].mean(0), atol=1e-15)


def test_canonical_pose_ignores_the_mugs_yaw_and_faces_away_from_the_camera(rng):
    cam = CAL.T_base_cam[:3, 3]
    tilt = np.eye(4)
    tilt[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.2, 0.0]))[0]  # a mug lying tilted: the general z
    for T in _table_poses(rng, 20) + [_table_poses(rng, 1)[0] @ tilt]:
        C = canonical_T_base_mug(T, CAL.T_base_cam)
        for yaw in rng.uniform(-np.pi, np.pi, 3):
            turned = T.copy()
            turned[:3, :3] = T[:3, :3] @ _Rz(yaw)
            np.testing.assert_allclose(canonical_T_base_mug(turned, CAL.T_base_cam), C, atol=1e-12)
        np.testing.assert_allclose(C[:3, 3], T[:3, 3], atol=1e-15)
        np.testing.assert_allclose(C[:3, 2], T[:3, 2], atol=1e-12)
        np.testing.assert_allclose(C[:3, :3].T @ C[:3, :3], np.eye(3), atol=1e-12)
        assert np.linalg.det(C[:3, :3]) == pytest.approx(1.0)
        assert C[:3, 0] @ (T[:3, 3] - cam) > 0


def test_canonical_pose_keeps_the_yaw_with_the_camera_on_the_axis():
    T = np.eye(4)
    T[:3, :3] = _Rz(0.7)
    T[:3, 3] = CAL.T_base_cam[:3, 3] - [0.0, 0.0, 0.5]  # straight below the camera
    np.testing.assert_array_equal(canonical_T_base_mug(T, CAL.T_base_cam), T)


def _canonical_points(T_canonical, Kin):
    """(9, 2) input pixels of the control points of the canonical pose, through the input's K."""
    T_cam_mug = np.linalg.inv(CAL.T_base_cam) @ T_canonical
    Xc = control_points_mug() @ T_cam_mug[:3, :3].T + T_cam_mug[:3, 3]
    uvw = Xc @ Kin.T
    return uvw[:, :2] / uvw[:, 2:]


def test_pnp_recovers_the_canonical_pose(rng):
    cr = _crop_resize()
    Kin = input_intrinsics(CAL.K, cr)
    for T in _table_poses(rng, 20):
        C = canonical_T_base_mug(T, CAL.T_base_cam)
        est = pose_from_points(_canonical_points(C, Kin), CAL.K, CAL.T_base_cam, cr)
        assert est is not None
        assert np.linalg.norm(est[:3, 3] - C[:3, 3]) < 1e-6
        assert _rotation_angle(est[:3, :3].T @ C[:3, :3]) < 1e-6


def test_pnp_under_pixel_noise_errs_mostly_along_the_view_ray(rng):
    """0.3 px of noise (input pixels, 416 px input): the depth comes from the mug's image size (about
    60 px across at about 1.07 m) and errs most (measured 2.5 mm rms, 10 mm worst of 400); across the
    ray the error follows Z * sigma / f_input (0.3 mm rms)."""
    cr = _crop_resize()
    Kin = input_intrinsics(CAL.K, cr)
    cam = CAL.T_base_cam[:3, 3]
    depth, across = [], []
    for T in _table_poses(rng, 100):
        C = canonical_T_base_mug(T, CAL.T_base_cam)
        uv = _canonical_points(C, Kin) + rng.normal(0.0, 0.3, (N_POINTS, 2))
        est = pose_from_points(uv, CAL.K, CAL.T_base_cam, cr)
        assert est is not None
        ray = (C[:3, 3] - cam) / np.linalg.norm(C[:3, 3] - cam)
        e = est[:3, 3] - C[:3, 3]
        depth.append(e @ ray)
        across.append(np.linalg.norm(e - (e @ ray) * ray))
    depth, across = np.abs(depth), np.array(across)
    assert np.sqrt(np.mean(depth**2)) < 0.005 and depth.max() < 0.015  # about 2x the measured
    assert np.sqrt(np.mean(across**2)) < 0.0006 and across.max() < 0.002


def test_pnp_refuses_non_finite_points():
    cr = _crop_resize()
    uv = np.full((N_POINTS, 2), 200.0)
    uv[3, 1] = np.nan
    assert pose_from_points(uv, CAL.K, CAL.T_base_cam, cr) is None
    uv[3, 1] = np.inf
    assert pose_from_points(uv, CAL.K, CAL.T_base_cam, cr) is None


@pytest.mark.parametrize("skew", [0.0, 2.5])
def test_input_intrinsics_is_the_crop_and_resize_of_the_projection(rng, skew):
    K = CAL.K.copy()
    K[0, 1] = skew
    for size in (64, 128, INPUT_SIZE):
        cr = _crop_resize(size)
        Kin = input_intrinsics(K, cr)
        T_cam_base = np.linalg.inv(CAL.T_base_cam)
        X = rng.uniform([-0.16, -0.62, 0.0], [0.16, -0.38, 0.1], (10, 3))
        Xc = X @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
        uvw = Xc @ Kin.T
        want = cr.full_to_input(project_full(K, CAL.T_base_cam, X))
        np.testing.assert_allclose(uvw[:, :2] / uvw[:, 2:], want, atol=1e-9, rtol=0)
