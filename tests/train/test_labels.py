import numpy as np
import pytest

import calibration
from lyrn_runtime.objects import MUG
from lyrn_runtime.preprocess import CropResize
from lyrn_train.labels import box_cell_intersection, ioc_and_owner, mug_box_input, project_points
from lyrn_train.presets import PRESETS


def _mug_pose(x, y, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, 0.0]
    return T


def test_projection_matches_opencv():
    import cv2

    cal = calibration.load()
    X = np.array([[0.1, -0.5, 0.02], [-0.1, -0.4, 0.1], [0.0, -0.6, 0.0]])
    T_cam_base = np.linalg.inv(cal.T_base_cam)
    rvec, _ = cv2.Rodrigues(T_cam_base[:3, :3])
    uv_cv, _ = cv2.projectPoints(X, rvec, T_cam_base[:3, 3], cal.K, np.zeros(5))
    np.testing.assert_allclose(project_points(cal.K, cal.T_base_cam, X), uv_cv[:, 0], atol=1e-6)


def test_cell_intersection_by_hand():
    # input 64 px, grid 4 -> 16 px cells; box from (8, 8) to (40, 24)
    m = box_cell_intersection(np.array([8.0, 8.0, 40.0, 24.0]), 64, 4)
    expected = np.zeros((4, 4))
    expected[0, :3] = [0.5 * 0.5, 1.0 * 0.5, 0.5 * 0.5]  # row 0 covers y 8..16 (half a cell)
    expected[1, :3] = [0.5 * 0.5, 1.0 * 0.5, 0.5 * 0.5]  # row 1 covers y 16..24
    np.testing.assert_allclose(m, expected)


def test_ioc_in_unit_interval_and_positive_exactly_over_boxes(rng):
    for _ in range(50):
        boxes = []
        for _ in range(rng.integers(1, 4)):
            x0, y0 = rng.uniform(0, 100, 2)
            boxes.append([x0, y0, x0 + rng.uniform(5, 40), min(y0 + rng.uniform(5, 40), 128)])
        boxes = np.clip(np.array(boxes), 0, 128)
        ioc, owner = ioc_and_owner(boxes, 128, 16)
        assert ioc.min() >= 0 and ioc.max() <= 1 + 1e-6
        cs = 8.0
        for r in range(16):
            for c in range(16):
                touched = any(
                    b[0] < (c + 1) * cs and b[2] > c * cs and b[1] < (r + 1) * cs and b[3] > r * cs
                    for b in boxes
                )
                assert (ioc[r, c] > 0) == touched
                assert (owner[r, c] >= 0) == touched


def test_owner_is_the_instance_covering_most():
    boxes = np.array([[0.0, 0.0, 10.0, 16.0], [10.0, 0.0, 16.0, 16.0]])
    ioc, owner = ioc_and_owner(boxes, 64, 4)
    assert owner[0, 0] == 0 and np.isclose(ioc[0, 0], 10 / 16)


def test_no_instances_gives_empty_maps():
    ioc, owner = ioc_and_owner(np.zeros((0, 4)), 64, 8)
    assert ioc.shape == (8, 8) and not ioc.any() and (owner == -1).all()


@pytest.mark.parametrize("preset", ["edge"])
def test_every_mug_in_the_workspace_covers_a_full_cell(preset, rng):
    """Runtime keeps cells with IoC > 0.6: every mug must fully cover a cell (FINDINGS.md)."""
    p = PRESETS[preset]
    cal = calibration.load()
    cr = CropResize(cal.crop, cal.image_size, p.input_size)
    worst = np.inf
    for _ in range(3000):
        T = _mug_pose(rng.uniform(-0.16, 0.16), rng.uniform(-0.62, -0.38), rng.uniform(-np.pi, np.pi))
        box = mug_box_input(cal.K, cal.T_base_cam, T, cr, MUG)
        assert 0 < box[0] < box[2] < p.input_size and 0 < box[1] < box[3] < p.input_size  # inside the crop
        ioc, _ = ioc_and_owner(box[None], p.input_size, p.grid)
        worst = min(worst, ioc.max())
        cells_wide = min(box[2] - box[0], box[3] - box[1]) / p.stride
        assert cells_wide >= 2.0, cells_wide
    assert worst == pytest.approx(1.0)
