"""Joint solve of camera intrinsics, camera pose ``T_base_cam``, board offset ``T_flange_board`` and
table height from ChArUco detections.

Pipeline:
1. views with too few corners are dropped (reported as detection failures);
2. intrinsics and distortion from ``cv2.calibrateCamera`` on every view's corners;
3. initial ``T_base_cam`` and ``T_flange_board`` from ``cv2.calibrateRobotWorldHandEye`` on the
   flange views (board pose from step 2, flange pose from the joint angles);
4. one ``scipy.optimize.least_squares`` refinement over the reprojection error of every corner in
   every view: camera pose, board offset, intrinsics (optional) and, for the board lying on the
   table, a planar pose per table view plus the shared table height;
5. views whose RMS residual is large are dropped (reported) and step 4 is repeated.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares

from calibration.board import BoardConfig, corners_3d
from calibration.io import Calibration
from calibration.problem import _pose, _Problem, _std, project
from calibration.views import FLANGE, TABLE, View
from lyrn_runtime.errors import LyrnError
from lyrn_runtime.kinematics import forward_kinematics

_DIST_MODELS = {"none": 0, "k1k2": 2, "k1k2p": 4, "full": 5}


class SolveError(LyrnError, ValueError):
    """The calibration cannot be solved from the given views (the message says why)."""


@dataclass(frozen=True)
class SolveConfig:
    min_views: int = 6  # flange views needed after dropping outliers
    min_corners: int = 8  # corners for a view to count as a detection
    refine_intrinsics: bool = True
    # none | k1k2 | k1k2p (k1 k2 p1 p2) | full (k1 k2 p1 p2 k3). Default radial only: with a planar board
    # and a narrow field of view the tangential terms trade off against principal point and camera rotation.
    dist_model: str = "k1k2"
    outlier_px: float = (
        1.5  # px: a view whose RMS exceeds max(outlier_px, outlier_factor * median) is dropped
    )
    outlier_factor: float = 4.0
    max_outlier_rounds: int = 3
    table_height_prior: float = 0.0  # m, used (and flagged) only when there is no table view

    def __post_init__(self):
        if self.min_views < 3:
            raise ValueError(f"min_views must be >= 3 (hand-eye needs 3 poses), got {self.min_views}")
        if self.min_corners < 4:
            raise ValueError(f"min_corners must be >= 4, got {self.min_corners}")
        if self.dist_model not in _DIST_MODELS:
            raise ValueError(f"dist_model must be one of {sorted(_DIST_MODELS)}, got {self.dist_model!r}")
        if self.outlier_px <= 0 or self.outlier_factor <= 1:
            raise ValueError(
                f"outlier_px must be > 0 and outlier_factor > 1, got {self.outlier_px}, {self.outlier_factor}"
            )


@dataclass
class SolveResult:
    calibration: Calibration
    T_flange_board: np.ndarray  # (4, 4)
    table_height: float
    rms_px: float
    per_view_rms: dict  # name -> px
    dropped: list  # [{"name", "reason"}]
    initial: dict  # the closed-form estimates before refinement
    std: dict = field(default_factory=dict)  # 1-sigma from the Gauss-Newton covariance


# --- small geometry helpers ------------------------------------------------------------------------
def T_base_table_board(x: float, y: float, yaw: float, z_face: float) -> np.ndarray:
    """Pose of a board lying printed face up: board z (into the board) = -z of the base."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])  # Rz(yaw) @ Rx(pi)
    T[:3, 3] = (x, y, z_face)
    return T


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# --- the solver ------------------------------------------------------------------------------------
def _initial_intrinsics(views: list[View], board: BoardConfig, image_size: tuple, dist_model: str):
    obj = corners_3d(board)
    objp = [obj[v.detection.ids].astype(np.float32) for v in views]
    imgp = [v.detection.uv.astype(np.float32).reshape(-1, 1, 2) for v in views]
    flags = cv2.CALIB_FIX_K3
    if dist_model in ("none", "k1k2"):
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if dist_model == "none":
        flags |= cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2
    if dist_model == "full":
        flags &= ~cv2.CALIB_FIX_K3
    W, H = image_size
    K0 = np.array([[float(max(W, H)), 0, W / 2.0], [0, float(max(W, H)), H / 2.0], [0, 0, 1]])
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        objp, imgp, (W, H), K0, np.zeros(5), flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS
    )
    T_cam_board = [_pose(np.ravel(r), np.ravel(t)) for r, t in zip(rvecs, tvecs, strict=True)]
    return float(rms), np.asarray(K, float), np.asarray(dist, float).ravel(), T_cam_board


def _hand_eye(views: list[View], T_cam_board: list[np.ndarray]):
    """AX = ZB in OpenCV's robot-world/hand-eye naming: 'cam' <- board, 'world' <- camera,
    'gripper' <- flange. Returns (T_cam_base, T_flange_board)."""
    T_board_cam = [np.linalg.inv(T) for T in T_cam_board]
    T_flange_base = [np.linalg.inv(forward_kinematics(v.q)) for v in views]
    R_base2world, t_base2world, R_gripper2cam, t_gripper2cam = cv2.calibrateRobotWorldHandEye(
        [T[:3, :3] for T in T_board_cam],
        [T[:3, 3:4].copy() for T in T_board_cam],
        [T[:3, :3] for T in T_flange_base],
        [T[:3, 3:4].copy() for T in T_flange_base],
    )
    T_cam_base = np.eye(4)
    T_cam_base[:3, :3], T_cam_base[:3, 3] = R_base2world, np.ravel(t_base2world)
    T_board_flange = np.eye(4)
    T_board_flange[:3, :3], T_board_flange[:3, 3] = R_gripper2cam, np.ravel(t_gripper2cam)
    return T_cam_base, np.linalg.inv(T_board_flange)


def _initial_table(T_base_cam: np.ndarray, T_cam_board: list[np.ndarray], board: BoardConfig):
    planar, z = [], []
    for T in T_cam_board:
        T_bb = T_base_cam @ T
        planar.append([T_bb[0, 3], T_bb[1, 3], np.arctan2(T_bb[1, 0], T_bb[0, 0])])
        z.append(T_bb[2, 3] - board.thickness)
    return float(np.median(z)), np.array(planar)


def _default_crop(image_size: tuple) -> tuple:
    W, H = image_size
    s = min(W, H)
    return ((W - s) // 2, (H - s) // 2, s, s)


def solve(
    views: list[View],
    board: BoardConfig,
    image_size: tuple,
    cfg: SolveConfig | None = None,
    T_flange_board_guess: np.ndarray | None = None,
    crop: tuple | None = None,
    provenance: dict | None = None,
    log=None,
) -> SolveResult:
    """Solve the calibration from ``views`` (see the module docstring); raises ``SolveError``."""
    cfg = cfg or SolveConfig()
    log = log or (lambda msg: None)
    image_size = tuple(int(v) for v in image_size)
    if not views:
        raise SolveError("no views given")
    dropped = [
        {"name": v.name, "reason": f"detection failure: {len(v.detection)} corners < {cfg.min_corners}"}
        for v in views
        if len(v.detection) < cfg.min_corners
    ]
    good = [v for v in views if len(v.detection) >= cfg.min_corners]
    n_flange = sum(v.kind == FLANGE for v in good)
    if not good:
        raise SolveError(
            f"no board detections: none of the {len(views)} views shows >= {cfg.min_corners} "
            "ChArUco corners (check the board config, lighting and that the board is in view)"
        )
    if n_flange < cfg.min_views:
        raise SolveError(
            f"too few views: {n_flange} flange views with the board detected, need >= "
            f"{cfg.min_views} ({len(dropped)} of {len(views)} views failed detection)"
        )
    for d in dropped:
        log(f"dropped {d['name']}: {d['reason']}")

    n_dist = _DIST_MODELS[cfg.dist_model]
    for round_ in range(cfg.max_outlier_rounds + 1):
        res = _solve_once(good, board, image_size, cfg, n_dist)
        prob, x, initial = res
        rms = prob.per_view_rms(x)
        med = float(np.median(list(rms.values())))
        limit = max(cfg.outlier_px, cfg.outlier_factor * med)
        bad = [n for n, r in rms.items() if r > limit]
        if not bad or round_ == cfg.max_outlier_rounds:
            break
        worst = max(bad, key=rms.get)  # drop one at a time: a bad view inflates everyone's residual
        dropped.append({"name": worst, "reason": f"large residual: RMS {rms[worst]:.2f} px > {limit:.2f} px"})
        log(f"dropped {worst}: RMS {rms[worst]:.2f} px > {limit:.2f} px")
        good = [v for v in good if v.name != worst]
        if sum(v.kind == FLANGE for v in good) < cfg.min_views:
            raise SolveError(f"too few views after dropping outliers: need >= {cfg.min_views} flange views")

    T_cb, T_fb, K, dist, h, _planar = prob.unpack(x)
    r = prob.residuals(x).reshape(-1, 2)
    err = np.linalg.norm(r, axis=1)
    std = _std(prob, x)
    table_measured = h is not None
    h = float(h) if table_measured else float(cfg.table_height_prior)
    T_base_cam = np.linalg.inv(T_cb)
    residuals = {
        "rms_px": float(np.sqrt(np.mean(err**2))),
        "median_px": float(np.median(err)),
        "max_px": float(err.max()),
        "n_corners": int(len(err)),
        "n_views_used": {"flange": len(prob.flange), "table": len(prob.table)},
        "per_view_rms_px": rms,
        "dropped_views": dropped,
        "T_flange_board": T_fb.tolist(),
        "std": std,
        "table_height_measured": table_measured,
    }
    if T_flange_board_guess is not None:
        G = np.asarray(T_flange_board_guess, float)
        residuals["board_offset_vs_guess"] = {
            "position_m": float(np.linalg.norm(G[:3, 3] - T_fb[:3, 3])),
            "rotation_deg": rotation_angle_deg(G[:3, :3], T_fb[:3, :3]),
        }
    prov = {
        "source": "lyrn calibrate",
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "board": board.to_dict(),
        "solver": asdict(cfg),
        "n_views_given": len(views),
        **(provenance or {}),
    }
    calib = Calibration(
        K=K,
        dist=dist,
        image_size=image_size,
        T_base_cam=_orthonormalise(T_base_cam),
        table_height=h,
        crop=tuple(crop) if crop is not None else _default_crop(image_size),
        residuals=residuals,
        provenance=prov,
    )
    return SolveResult(calib, T_fb, h, residuals["rms_px"], rms, dropped, initial, std)


def _solve_once(views: list[View], board: BoardConfig, image_size: tuple, cfg: SolveConfig, n_dist: int):
    flange = [v for v in views if v.kind == FLANGE]
    table = [v for v in views if v.kind == TABLE]
    rms0, K, dist, T_cam_board = _initial_intrinsics(flange + table, board, image_size, cfg.dist_model)
    T_cam_base, T_flange_board = _hand_eye(flange, T_cam_board[: len(flange)])
    h, planar = (
        _initial_table(np.linalg.inv(T_cam_base), T_cam_board[len(flange) :], board)
        if table
        else (None, None)
    )
    initial = {
        "calibrate_camera_rms_px": rms0,
        "K": K.tolist(),
        "T_base_cam": np.linalg.inv(T_cam_base).tolist(),
        "T_flange_board": T_flange_board.tolist(),
        "table_height": h,
    }
    prob = _Problem(views, board, n_dist, cfg.refine_intrinsics)
    x0 = prob.pack(T_cam_base, T_flange_board, K, dist, h, planar)
    sol = least_squares(prob.residuals, x0, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12)
    return prob, sol.x, initial


def _orthonormalise(T: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T = T.copy()
    T[:3, :3] = U @ Vt
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def errors_vs_truth(result: SolveResult, truth: Calibration, T_flange_board_true: np.ndarray) -> dict:
    """Errors of a solve against a known camera (simulator): SI units, degrees, px and %."""
    c = result.calibration
    f_true = 0.5 * (truth.K[0, 0] + truth.K[1, 1])
    return {
        "camera_position_mm": 1e3 * float(np.linalg.norm(c.T_base_cam[:3, 3] - truth.T_base_cam[:3, 3])),
        "camera_rotation_deg": rotation_angle_deg(c.T_base_cam[:3, :3], truth.T_base_cam[:3, :3]),
        "focal_pct": 100.0
        * float(max(abs(c.K[0, 0] - truth.K[0, 0]), abs(c.K[1, 1] - truth.K[1, 1])) / f_true),
        "principal_point_px": float(np.linalg.norm(c.K[:2, 2] - truth.K[:2, 2])),
        "board_offset_mm": 1e3
        * float(np.linalg.norm(result.T_flange_board[:3, 3] - T_flange_board_true[:3, 3])),
        "board_offset_deg": rotation_angle_deg(result.T_flange_board[:3, :3], T_flange_board_true[:3, :3]),
        "table_height_mm": 1e3 * abs(c.table_height - truth.table_height),
        "reprojection_rms_px": result.rms_px,
    }


__all__ = [
    "FLANGE",
    "TABLE",
    "SolveConfig",
    "SolveError",
    "SolveResult",
    "T_base_table_board",
    "View",
    "errors_vs_truth",
    "project",
    "rotation_angle_deg",
    "solve",
]
