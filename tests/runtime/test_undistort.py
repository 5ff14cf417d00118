"""Lens distortion at run time: ``Calibration.project`` against a hand-written Brown-Conrady model and the
pinhole, the undistortion remap against the projection, and the real camera path applying it."""

import dataclasses

import cv2
import numpy as np
import pytest

from lyrn_runtime.calibration_file import Calibration, load
from lyrn_runtime.camera import OpenCVCamera
from lyrn_runtime.undistort import FrameSizeError, UndistortConfig, Undistorter, scale_K

DIST = np.array([-0.28, 0.11, 1.5e-3, -8e-4, -0.02])  # a strong wide-angle lens: tens of px at the edges


def _calib(dist=DIST, skew=0.0) -> Calibration:
    c = load()
    K = c.K.copy()
    K[0, 1] = skew
    return dataclasses.replace(c, K=K, dist=np.asarray(dist, float))


def _workspace_points(n=60, seed=0) -> np.ndarray:
    """(n, 3) base-frame points on and above the table, spread over the camera's view."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.9, -0.1, n), rng.uniform(0, 0.3, n)])


def _pinhole(c: Calibration, X: np.ndarray) -> np.ndarray:
    Xc = X @ c.T_cam_base[:3, :3].T + c.T_cam_base[:3, 3]
    uvw = Xc @ c.K.T
    return uvw[:, :2] / uvw[:, 2:3]


def _brown_conrady(c: Calibration, X: np.ndarray) -> np.ndarray:
    Xc = X @ c.T_cam_base[:3, :3].T + c.T_cam_base[:3, 3]
    x, y = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    k1, k2, p1, p2, k3 = np.pad(c.dist, (0, 8 - len(c.dist)))[:5]  # k4..k6 are 0 in these tests
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    fx, s, cx, fy, cy = c.K[0, 0], c.K[0, 1], c.K[0, 2], c.K[1, 1], c.K[1, 2]
    return np.column_stack([fx * xd + s * yd + cx, fy * yd + cy])


# ---------------------------------------------------------------------------------------------- projection
def test_zero_distortion_projects_as_the_pinhole():
    c, X = load(), _workspace_points()
    assert not np.any(c.dist)
    np.testing.assert_allclose(c.project(X), _pinhole(c, X), atol=1e-9)
    np.testing.assert_allclose(c.project(X, undistorted=True), _pinhole(c, X), atol=1e-9)


@pytest.mark.parametrize("dist", [DIST, DIST[:4], np.r_[DIST, 0.0, 0.0, 0.0]])
@pytest.mark.parametrize("skew", [0.0, 2.5])
def test_projection_is_brown_conrady(dist, skew):
    c, X = _calib(dist, skew), _workspace_points()
    uv = c.project(X)
    np.testing.assert_allclose(uv, _brown_conrady(c, X), atol=1e-6)
    assert np.abs(uv - _pinhole(c, X)).max() > 5.0  # the distortion is not negligible here
    np.testing.assert_allclose(c.project(X, undistorted=True), _pinhole(c, X), atol=1e-6)


def test_projection_shapes():
    c = _calib()
    assert c.project(np.zeros((0, 3))).shape == (0, 2)
    assert c.project(np.array([0.0, -0.5, 0.0])).shape == (1, 2)


# -------------------------------------------------------------------------------------------- undistortion
def test_zero_distortion_is_skipped():
    frame = np.random.default_rng(0).integers(0, 256, (768, 1280, 3), dtype=np.uint8)
    for dist in (np.zeros(5), np.zeros(8), np.zeros(4)):
        u = Undistorter(load().K, dist, (1280, 768))
        assert u.identity and u(frame) is frame and not u._maps  # no maps built, the frame itself


def _blobs(size: tuple, centres: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """(H, W, 3) uint8 image of Gaussian dots at sub-pixel ``centres`` (N, 2)."""
    W, H = size
    img = np.zeros((H, W), np.float32)
    r = int(4 * sigma) + 1
    for u, v in centres:
        x0, y0 = int(round(u)), int(round(v))
        ys, xs = np.mgrid[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1]
        img[ys, xs] += np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * sigma**2))
    return cv2.cvtColor(np.clip(255 * img, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def _centroids(img: np.ndarray, centres: np.ndarray, r: int = 6) -> np.ndarray:
    g = img[..., 0].astype(float)
    out = []
    for u, v in centres:
        x0, y0 = int(round(u)), int(round(v))
        ys, xs = np.mgrid[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1]
        w = g[ys, xs]
        out.append([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])
    return np.array(out)


def _inside(uv: np.ndarray, size: tuple, margin: int = 12) -> np.ndarray:
    lo, hi = np.array([margin, margin]), np.array(size) - margin
    return np.all((uv > lo) & (uv < hi), axis=1)


@pytest.mark.parametrize("skew", [0.0, 2.5])
@pytest.mark.parametrize("fixed_point", [True, False])
def test_undistorted_frame_shows_points_at_the_pinhole_projection(skew, fixed_point):
    c = _calib(skew=skew)
    X = _workspace_points(200)
    raw, ideal = c.project(X), c.project(X, undistorted=True)
    keep = _inside(raw, c.image_size) & _inside(ideal, c.image_size)
    raw, ideal = raw[keep][:40], ideal[keep][:40]
    assert len(raw) >= 20 and np.abs(raw - ideal).max() > 10.0
    u = Undistorter.from_calibration(c, UndistortConfig(fixed_point=fixed_point))
    out = u(_blobs(c.image_size, raw))
    assert out.shape == (c.image_size[1], c.image_size[0], 3) and out.dtype == np.uint8
    np.testing.assert_allclose(_centroids(out, ideal), ideal, atol=0.1)


def test_a_frame_at_another_scale_gets_its_own_maps():
    c = _calib()
    u = Undistorter.from_calibration(c)
    size = (640, 384)
    X = _workspace_points(200)
    Ks = scale_K(c.K, c.image_size, size)
    cs = dataclasses.replace(c, K=Ks, image_size=size, crop=(128, 0, 384, 384))
    raw, ideal = cs.project(X), cs.project(X, undistorted=True)
    keep = _inside(raw, size) & _inside(ideal, size)
    out = u(_blobs(size, raw[keep][:30]))
    assert set(u._maps) == {c.image_size, size}
    np.testing.assert_allclose(_centroids(out, ideal[keep][:30]), ideal[keep][:30], atol=0.1)
    with pytest.raises(FrameSizeError, match="does not have the aspect of the calibrated 1280x768"):
        u(np.zeros((480, 640, 3), np.uint8))


def test_the_undistorted_crop_keeps_the_calibrated_K():
    """The remap's new camera matrix is K: the image centre (the principal point) does not move."""
    c = _calib()
    m1, m2 = Undistorter(c.K, c.dist, c.image_size, UndistortConfig(fixed_point=False)).maps(c.image_size)
    cx, cy = int(c.K[0, 2]), int(c.K[1, 2])
    assert abs(m1[cy, cx] - cx) < 1e-3 and abs(m2[cy, cx] - cy) < 1e-3


# -------------------------------------------------------------------------------------- the real camera path
def _video(path, frames: list) -> None:
    h, w = frames[0].shape[:2]
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    assert wr.isOpened()
    for f in frames:
        wr.write(f)
    wr.release()


def test_opencv_camera_undistorts_each_new_frame_once(tmp_path):
    video = tmp_path / "v.avi"
    _video(video, [np.full((48, 80, 3), 40 * i, np.uint8) for i in range(4)])
    calls = []

    def undistort(frame):
        calls.append(frame.shape)
        return 255 - frame

    now = [0.0]
    cam = OpenCVCamera(str(video), clock=lambda: now[0], undistort=undistort)
    with cam:
        f0, _ = cam.read()
        f0_again, _ = cam.read()  # the same frame again: not remapped twice
        now[0] = 0.1
        f1, _ = cam.read()
    assert len(calls) == 2 and f0 is f0_again
    assert abs(int(f0.mean()) - 255) <= 3 and abs(int(f1.mean()) - 215) <= 3


def test_opencv_camera_without_undistort_returns_raw_frames(tmp_path):
    video = tmp_path / "v.avi"
    _video(video, [np.full((48, 80, 3), 120, np.uint8)])
    with OpenCVCamera(str(video), clock=lambda: 0.0) as cam:
        f, _ = cam.read()
    assert abs(int(f.mean()) - 120) <= 3
