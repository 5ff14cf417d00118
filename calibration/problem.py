"""The least-squares problem of the joint refinement (step 4 of ``calibration.solve``): parameter
packing, the OpenCV projection model, the reprojection residual of every corner in every view and the
parameters' 1-sigma uncertainties."""

from __future__ import annotations

import numpy as np

from calibration.board import BoardConfig, corners_3d
from calibration.views import FLANGE, TABLE, View
from lyrn_runtime.kinematics import forward_kinematics
from lyrn_runtime.se3 import matrix_to_rotvec, rotvec_to_matrix


def _pose(rvec: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotvec_to_matrix(np.asarray(rvec, float)), np.asarray(t, float).reshape(3)
    return T


def project(X_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """OpenCV pinhole + (k1 k2 p1 p2 k3) distortion of camera-frame points (N, 3) -> (N, 2) px."""
    d = np.zeros(5)
    d[: len(dist)] = dist[:5]
    x, y = X_cam[:, 0] / X_cam[:, 2], X_cam[:, 1] / X_cam[:, 2]
    r2 = x * x + y * y
    radial = 1.0 + d[0] * r2 + d[1] * r2 * r2 + d[4] * r2**3
    xd = x * radial + 2 * d[2] * x * y + d[3] * (r2 + 2 * x * x)
    yd = y * radial + d[2] * (r2 + 2 * y * y) + 2 * d[3] * x * y
    return np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)


class _Problem:
    """Parameter packing and residuals of the joint refinement."""

    def __init__(self, views: list[View], board: BoardConfig, n_dist: int, refine_intrinsics: bool):
        self.board, self.n_dist, self.refine_intr = board, n_dist, refine_intrinsics
        obj = corners_3d(board)
        self.flange = [v for v in views if v.kind == FLANGE]
        self.table = [v for v in views if v.kind == TABLE]
        fl_obs = [(i, v.detection) for i, v in enumerate(self.flange)]
        self.f_view = np.concatenate([np.full(len(d), i) for i, d in fl_obs]).astype(int)
        self.f_X = np.concatenate([obj[d.ids] for _, d in fl_obs])
        self.f_uv = np.concatenate([d.uv for _, d in fl_obs])
        T_bf = np.stack([forward_kinematics(v.q) for v in self.flange])  # (V, 4, 4)
        self.R_bf, self.t_bf = T_bf[:, :3, :3], T_bf[:, :3, 3]
        if self.table:
            self.t_view = np.concatenate([np.full(len(v.detection), i) for i, v in enumerate(self.table)])
            self.t_X = np.concatenate([obj[v.detection.ids] for v in self.table])
            self.t_uv = np.concatenate([v.detection.uv for v in self.table])
        self.n_table = len(self.table)

    # x = [r_cb(3) t_cb(3) r_fb(3) t_fb(3) | fx fy cx cy dist(n_dist) | h, (x y yaw) * n_table]
    def pack(self, T_cam_base, T_flange_board, K, dist, h, planar) -> np.ndarray:
        parts = [
            matrix_to_rotvec(T_cam_base[:3, :3]),
            T_cam_base[:3, 3],
            matrix_to_rotvec(T_flange_board[:3, :3]),
            T_flange_board[:3, 3],
        ]
        self.K0, self.dist0 = K.copy(), np.asarray(dist, float).copy()
        if self.refine_intr:
            parts += [[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.asarray(dist)[: self.n_dist]]
        if self.n_table:
            parts += [[h], np.asarray(planar, float).reshape(-1)]
        return np.concatenate([np.asarray(p, float).reshape(-1) for p in parts])

    def unpack(self, x: np.ndarray):
        T_cb, T_fb = _pose(x[0:3], x[3:6]), _pose(x[6:9], x[9:12])
        i = 12
        K, dist = self.K0.copy(), np.zeros(5)
        dist[: len(self.dist0)] = self.dist0[:5]
        if self.refine_intr:
            K[0, 0], K[1, 1], K[0, 2], K[1, 2] = x[i : i + 4]
            dist[:] = 0.0
            dist[: self.n_dist] = x[i + 4 : i + 4 + self.n_dist]
            i += 4 + self.n_dist
        h, planar = None, np.zeros((0, 3))
        if self.n_table:
            h, planar = float(x[i]), x[i + 1 : i + 1 + 3 * self.n_table].reshape(-1, 3)
        return T_cb, T_fb, K, dist, h, planar

    def residuals(self, x: np.ndarray) -> np.ndarray:
        T_cb, T_fb, K, dist, h, planar = self.unpack(x)
        X_f = self.f_X @ T_fb[:3, :3].T + T_fb[:3, 3]
        X_b = np.einsum("nij,nj->ni", self.R_bf[self.f_view], X_f) + self.t_bf[self.f_view]
        X_c = X_b @ T_cb[:3, :3].T + T_cb[:3, 3]
        res = [(project(X_c, K, dist) - self.f_uv).ravel()]
        if self.n_table:
            z_face = h + self.board.thickness
            px, py, yaw = planar[self.t_view].T
            c, s = np.cos(yaw), np.sin(yaw)
            X, Y = self.t_X[:, 0], self.t_X[:, 1]  # board z = 0 on the printed face
            X_b = np.stack([px + c * X + s * Y, py + s * X - c * Y, np.full_like(X, z_face)], axis=1)
            X_c = X_b @ T_cb[:3, :3].T + T_cb[:3, 3]
            res.append((project(X_c, K, dist) - self.t_uv).ravel())
        return np.concatenate(res)

    def per_view_rms(self, x: np.ndarray) -> dict:
        r = self.residuals(x).reshape(-1, 2)
        n_f = len(self.f_uv)
        out = {}
        for i, v in enumerate(self.flange):
            out[v.name] = float(np.sqrt(np.mean(np.sum(r[:n_f][self.f_view == i] ** 2, axis=1))))
        for i, v in enumerate(self.table):
            out[v.name] = float(np.sqrt(np.mean(np.sum(r[n_f:][self.t_view == i] ** 2, axis=1))))
        return out


def _std(prob: _Problem, x: np.ndarray) -> dict:
    """1-sigma parameter uncertainties from the Gauss-Newton covariance (numerical Jacobian)."""
    r0 = prob.residuals(x)
    J = np.empty((len(r0), len(x)))
    for j in range(len(x)):
        dx = np.zeros_like(x)
        dx[j] = 1e-6 * max(1.0, abs(x[j]))
        J[:, j] = (prob.residuals(x + dx) - prob.residuals(x - dx)) / (2 * dx[j])
    dof = max(len(r0) - len(x), 1)
    sigma2 = float(r0 @ r0) / dof
    try:
        C = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        return {}
    sd = np.sqrt(np.clip(np.diag(C), 0, None))
    out = {
        "T_cam_base_rotvec_rad": sd[0:3].tolist(),
        "T_cam_base_t_m": sd[3:6].tolist(),
        "T_flange_board_rotvec_rad": sd[6:9].tolist(),
        "T_flange_board_t_m": sd[9:12].tolist(),
    }
    i = 12
    if prob.refine_intr:
        out["fx_fy_cx_cy_px"] = sd[i : i + 4].tolist()
        i += 4 + prob.n_dist
    if prob.n_table:
        out["table_height_m"] = float(sd[i])
    return out
