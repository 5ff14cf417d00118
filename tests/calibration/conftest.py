"""Synthetic calibration captures: board corners projected through a known (perturbed) camera."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration import load
from calibration.board import BoardConfig, Detection, corners_3d
from calibration.capture import (
    PlanConfig,
    default_T_flange_board,
    perturb_calibration,
    perturb_pose,
    plan_views,
    table_board_poses,
)
from calibration.solve import FLANGE, TABLE, View
from lyrn_runtime.kinematics import forward_kinematics


def synthetic_views(seed: int, n_views: int = 15, n_table: int = 3, noise_px: float = 0.1):
    """(views, truth Calibration, T_flange_board_true, guess): detections = projection + Gaussian noise."""
    board = BoardConfig()
    nominal = load()
    truth = perturb_calibration(nominal, seed)
    guess = default_T_flange_board(board)
    T_fb = perturb_pose(guess, seed)
    rng = np.random.default_rng(seed)
    obj = corners_3d(board)
    W, H = truth.image_size

    def view(name, kind, T_base_board, q=None):
        T_cb = truth.T_cam_base @ T_base_board
        rvec, _ = cv2.Rodrigues(T_cb[:3, :3])
        uv, _ = cv2.projectPoints(obj, rvec, T_cb[:3, 3], truth.K, truth.dist)
        uv = uv.reshape(-1, 2) + rng.normal(0.0, noise_px, (len(obj), 2))
        ok = (uv[:, 0] > 0) & (uv[:, 1] > 0) & (uv[:, 0] < W - 1) & (uv[:, 1] < H - 1)
        return View(name, kind, Detection(np.flatnonzero(ok), uv[ok]), q)

    qs = plan_views(nominal, board, guess, PlanConfig(n_views=n_views, seed=seed))
    views = [view(f"f{i:02d}", FLANGE, forward_kinematics(q) @ T_fb, q) for i, q in enumerate(qs)]
    views += [
        view(f"t{i}", TABLE, T) for i, T in enumerate(table_board_poses(board, truth.table_height, n_table))
    ]
    return views, truth, T_fb, guess, board


@pytest.fixture(scope="session")
def synthetic():
    return synthetic_views
