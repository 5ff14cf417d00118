import numpy as np
import pytest

from calibration.board import Detection
from calibration.solve import SolveConfig, SolveError, View, errors_vs_truth, solve

TARGETS = {
    "camera_position_mm": 2.0,
    "camera_rotation_deg": 0.1,
    "focal_pct": 0.5,
    "table_height_mm": 1.0,
    "reprojection_rms_px": 0.5,
}


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_recovers_perturbed_camera(synthetic, seed):
    views, truth, T_fb, guess, board = synthetic(seed)
    r = solve(views, board, truth.image_size, T_flange_board_guess=guess)
    e = errors_vs_truth(r, truth, T_fb)
    for k, limit in TARGETS.items():
        assert e[k] <= limit, (k, e[k])
    assert e["board_offset_mm"] < 1.0 and e["principal_point_px"] < 2.0
    assert r.dropped == []
    assert r.calibration.residuals["table_height_measured"]
    # the measured guess is not the answer: the solve moved away from it towards the truth
    assert r.calibration.residuals["board_offset_vs_guess"]["position_m"] > 1e-3


def test_outlier_view_is_dropped_and_reported(synthetic):
    views, truth, T_fb, guess, board = synthetic(4)
    bad = views[3]
    views[3] = View(bad.name, bad.kind, Detection(bad.detection.ids, bad.detection.uv + [25.0, -12.0]), bad.q)
    r = solve(views, board, truth.image_size, T_flange_board_guess=guess)
    assert [d["name"] for d in r.dropped] == [bad.name]
    assert "large residual" in r.dropped[0]["reason"]
    assert errors_vs_truth(r, truth, T_fb)["camera_position_mm"] < 2.0


def test_detection_failures_are_reported(synthetic):
    views, truth, _, guess, board = synthetic(5)
    views[0] = View(views[0].name, views[0].kind, Detection(np.zeros(0, int), np.zeros((0, 2))), views[0].q)
    r = solve(views, board, truth.image_size)
    assert r.dropped[0]["name"] == views[0].name and "detection failure" in r.dropped[0]["reason"]


def test_too_few_views_is_a_clear_error(synthetic):
    views, truth, _, _, board = synthetic(6, n_views=4, n_table=0)
    with pytest.raises(SolveError, match="too few views"):
        solve(views, board, truth.image_size, SolveConfig(min_views=6))


def test_no_detections_is_a_clear_error(synthetic):
    views, truth, _, _, board = synthetic(6, n_views=6, n_table=0)
    empty = [View(v.name, v.kind, Detection(np.zeros(0, int), np.zeros((0, 2))), v.q) for v in views]
    with pytest.raises(SolveError, match="no board detections"):
        solve(empty, board, truth.image_size)
    with pytest.raises(SolveError, match="no views"):
        solve([], board, truth.image_size)


def test_without_table_views_height_is_flagged(synthetic):
    views, truth, _, _, board = synthetic(7, n_views=10, n_table=0)
    r = solve(views, board, truth.image_size, SolveConfig(table_height_prior=0.0))
    assert not r.calibration.residuals["table_height_measured"]


def test_config_validation():
    with pytest.raises(ValueError, match="dist_model"):
        SolveConfig(dist_model="fisheye")
    with pytest.raises(ValueError, match="min_views"):
        SolveConfig(min_views=2)
