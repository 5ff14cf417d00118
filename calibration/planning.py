"""Planning of calibration views: the nominal board bracket on the flange, joint configurations that show
the whole board to the nominal camera (reachable, above the table, not hidden by the arm), and poses of
the board lying on the table."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.board import BoardConfig, outline_3d
from calibration.io import Calibration
from calibration.solve import T_base_table_board
from lyrn_runtime.kinematics import Q_HOME, inverse_kinematics, joint_frames, wrap_to_pi
from lyrn_runtime.se3 import rotvec_to_matrix

ELBOW = 2  # joint index of the elbow


def default_T_flange_board(
    board: BoardConfig, side_offset: float = 0.045, standoff: float = 0.01
) -> np.ndarray:
    """The nominal bracket: the plate stands beside the gripper in the plane ``y_f = side_offset``
    (parallel to the flange axis), its long side along flange z starting ``standoff`` beyond the
    flange face, printed face towards flange +y (so the plate hides the gripper from the camera).

    Board axes in the flange frame: x_b = z_f, y_b = -x_f, z_b = -y_f (printed-face normal = +y_f).
    """
    w, _h = board.size
    R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # columns: x_b, y_b, z_b
    centre_f = np.array([0.0, side_offset, standoff + board.margin + w / 2.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, centre_f - R @ board.center
    return T


@dataclass(frozen=True)
class PlanConfig:
    n_views: int = 20
    depth: tuple = (0.55, 0.95)  # m, board centre distance from the camera along its ray
    tilt_deg: tuple = (15.0, 40.0)  # angle between the board normal and the direction to the camera
    image_margin_px: float = 20.0  # the whole plate must project this far inside the image
    min_flange_z: float = 0.12  # m above the table top for the flange
    min_board_z: float = 0.06  # m above the table top for the lowest plate corner
    # m above the table top for the elbow, wrist and flange frames and the plate corners all along the
    # joint-space line of the move to a view (the path moveJ takes): views whose move swept the forearm
    # into the table stopped the simulated arm (calibrate --sim --physics)
    min_path_z: float = 0.05
    path_samples: int = 24  # points checked along each move
    seed: int = 0
    max_tries: int = 4000

    def __post_init__(self):
        if self.n_views < 3:
            raise ValueError(f"n_views must be >= 3, got {self.n_views}")
        if not (0.1 <= self.depth[0] < self.depth[1] <= 3.0):
            raise ValueError(f"depth must be (near, far) with 0.1 <= near < far <= 3 m, got {self.depth}")
        if not (0.0 <= self.tilt_deg[0] < self.tilt_deg[1] < 80.0):
            raise ValueError(f"tilt_deg must be (lo, hi) within [0, 80) deg, got {self.tilt_deg}")


def _look_rotation(n_out: np.ndarray, roll: float) -> np.ndarray:
    """Rotation of a board whose printed face normal (-z_b) is ``n_out``, rolled by ``roll`` about it."""
    z = -n_out / np.linalg.norm(n_out)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R0 = np.stack([x, y, z], axis=1)
    return R0 @ rotvec_to_matrix(np.array([0.0, 0.0, roll]))


def _arm_hides_board(q: np.ndarray, T_base_board: np.ndarray, calib: Calibration, board: BoardConfig) -> bool:
    """Rough check: does a point of the forearm or wrist lie between the camera and the plate?"""
    frames = joint_frames(q)
    pts = []
    for a, b in zip(frames[2:6], frames[3:7], strict=True):
        for s in np.linspace(0.0, 1.0, 6):
            pts.append((1 - s) * a[:3, 3] + s * b[:3, 3])
    pts = np.array(pts)
    T_cb = calib.T_cam_base
    quad = calib.project(outline_3d(board) @ T_base_board[:3, :3].T + T_base_board[:3, 3])
    centre_c = T_cb[:3, :3] @ (T_base_board[:3, :3] @ board.center + T_base_board[:3, 3]) + T_cb[:3, 3]
    pc = pts @ T_cb[:3, :3].T + T_cb[:3, 3]
    uv = calib.project(pts)
    grow = 60.0  # px, link radius at working distance
    c = quad.mean(axis=0)
    quad_big = (c + (quad - c) * (1.0 + grow / np.linalg.norm(quad - c, axis=1, keepdims=True))).astype(
        np.float32
    )
    for p, z in zip(uv, pc[:, 2], strict=True):
        if z < centre_c[2] and cv2.pointPolygonTest(quad_big, (float(p[0]), float(p[1])), False) >= 0:
            return True
    return False


def plan_views(
    calib: Calibration,
    board: BoardConfig,
    T_flange_board: np.ndarray,
    cfg: PlanConfig | None = None,
    accept: Callable[[np.ndarray], bool] | None = None,
    path_ok: Callable[[np.ndarray], bool] | None = None,
) -> list[np.ndarray]:
    """Joint configurations showing the whole board to the (nominal) camera ``calib``: board centres
    stratified over the image and over depth, tilted towards the camera by ``tilt_deg`` about varied
    axes, reachable elbow-up, plate above the table, arm not in front of the board. ``accept(q)``
    adds a check (e.g. the simulator's collision and occlusion tests); each move from the view before
    (from ``Q_HOME`` for the first) must pass ``path_clear``, and ``path_ok(q)`` on its points where given
    (e.g. the simulator's self-collision test). Ordered for short moves."""
    cfg = cfg or PlanConfig()
    rng = np.random.default_rng(cfg.seed)
    W, H = calib.image_size
    Kinv = np.linalg.inv(calib.K)
    R_bc, t_bc = calib.T_base_cam[:3, :3], calib.T_base_cam[:3, 3]
    nx, ny = 4, 3
    cells = [(i, j) for j in range(ny) for i in range(nx)]
    out: list[np.ndarray] = []
    q_prev = Q_HOME.copy()
    tries = 0
    while len(out) < cfg.n_views:
        tries += 1
        if tries > cfg.max_tries:
            raise RuntimeError(
                f"planned only {len(out)} of {cfg.n_views} views in {cfg.max_tries} tries; "
                "widen depth/tilt ranges or check the nominal camera"
            )
        ci, cj = (
            cells[len(out) % len(cells)] if tries < cfg.max_tries // 2 else cells[rng.integers(len(cells))]
        )
        u = (0.1 + 0.8 * (ci + rng.uniform()) / nx) * W
        v = (0.1 + 0.8 * (cj + rng.uniform()) / ny) * H
        ray_c = Kinv @ np.array([u, v, 1.0])
        depth = rng.uniform(*cfg.depth)
        centre = R_bc @ (ray_c / np.linalg.norm(ray_c) * depth) + t_bc
        to_cam = (t_bc - centre) / np.linalg.norm(t_bc - centre)
        tilt = np.radians(rng.uniform(*cfg.tilt_deg))
        axis = np.cross(to_cam, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        n_out = rotvec_to_matrix(axis * tilt) @ to_cam
        R = _look_rotation(n_out, rng.uniform(-np.pi, np.pi))
        T_base_board = np.eye(4)
        T_base_board[:3, :3], T_base_board[:3, 3] = R, centre - R @ board.center
        T_base_flange = T_base_board @ np.linalg.inv(T_flange_board)
        if T_base_flange[2, 3] < cfg.min_flange_z + calib.table_height:
            continue
        corners_b = outline_3d(board) @ R.T + T_base_board[:3, 3]
        if corners_b[:, 2].min() < cfg.min_board_z + calib.table_height:
            continue
        uv = calib.project(corners_b)
        m = cfg.image_margin_px
        if uv[:, 0].min() < m or uv[:, 1].min() < m or uv[:, 0].max() > W - m or uv[:, 1].max() > H - m:
            continue
        ik = inverse_kinematics(T_base_flange, q_seed=q_prev, rng=rng)
        if not ik.success:
            continue
        q = ik.q.copy()
        # the elbow cannot turn through +-pi (the forearm folds into the upper arm): its equivalent in
        # [-pi, pi) is the one a joint move reaches; IK's nearest-to-seed wrap let it drift to 4.6 rad, and
        # the move there stopped on self-contact (calibrate --sim --physics)
        q[ELBOW] = wrap_to_pi(q[ELBOW])
        if np.abs(q - q_prev).max() > 2.5 or _arm_hides_board(q, T_base_board, calib, board):
            continue
        if accept is not None and not accept(q):
            continue
        if not path_clear(q_prev, q, T_flange_board, board, calib.table_height + cfg.min_path_z,
                          cfg.path_samples, path_ok):
            continue
        out.append(q)
        q_prev = q
    return out


def path_clear(q_a: np.ndarray, q_b: np.ndarray, T_flange_board: np.ndarray, board: BoardConfig, z_min: float,
               samples: int = 24, path_ok: Callable[[np.ndarray], bool] | None = None) -> bool:
    """Whether the joint-space line from ``q_a`` to ``q_b`` (rad; the path of ``moveJ``) keeps the frames from
    the elbow on (``joint_frames``; a straight link's lowest point is one of its ends) and the board plate's
    corners above ``z_min`` (m, base frame), and passes ``path_ok`` at every point where given. The height
    test is kinematic, so the real arm's plan is checked too."""
    q_a, q_b = np.asarray(q_a, float), np.asarray(q_b, float)
    plate = np.c_[outline_3d(board), np.ones(len(outline_3d(board)))]  # (4, 4) homogeneous, board frame
    for s in np.linspace(0.0, 1.0, max(2, samples)):
        frames = joint_frames(q_a + s * (q_b - q_a))
        if min(F[2, 3] for F in frames[2:]) < z_min:
            return False
        if ((frames[-1] @ T_flange_board @ plate.T)[2]).min() < z_min:
            return False
        if path_ok is not None and not path_ok(q_a + s * (q_b - q_a)):
            return False
    return True


def table_board_poses(board: BoardConfig, table_height: float, n: int = 4, seed: int = 0) -> list[np.ndarray]:
    """Poses of the board lying on the table around the mug workspace (x in [-0.16, 0.16],
    y in [-0.62, -0.38] m), printed face up, yaw varied."""
    rng = np.random.default_rng(seed)
    spots = [(-0.1, -0.45), (0.1, -0.55), (0.1, -0.42), (-0.1, -0.58), (0.0, -0.5), (0.0, -0.4)]
    out = []
    for i in range(n):
        x, y = spots[i % len(spots)]
        yaw = rng.uniform(-0.6, 0.6) + (np.pi if i % 2 else 0.0)
        T = T_base_table_board(0.0, 0.0, yaw, table_height + board.thickness)
        T[:3, 3] -= T[:3, :3] @ board.center - np.array([x, y, 0.0])  # centre at (x, y)
        out.append(T)
    return out


def first_unsafe_move(q_start: np.ndarray | None, qs: list, T_flange_board: np.ndarray, board: BoardConfig,
                      z_min: float, samples: int = 24) -> int | None:
    """The index in ``qs`` of the first move (from ``q_start``, then from view to view) that fails
    ``path_clear``, or None when every move is clear; without ``q_start`` the first move is not checked."""
    prev = None if q_start is None else np.asarray(q_start, float)
    for i, q in enumerate(qs):
        if prev is not None and not path_clear(prev, q, T_flange_board, board, z_min, samples):
            return i
        prev = np.asarray(q, float)
    return None

