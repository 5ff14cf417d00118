"""SE(3) / so(3) helpers: hat, vee, exp, log, rotation vectors. Twists are ordered ``(omega, v)``."""

from __future__ import annotations

import numpy as np


def hat(xi: np.ndarray) -> np.ndarray:
    """``(omega, v)`` (6,) -> se(3) matrix (4x4)."""
    w, v = xi[:3], xi[3:]
    return np.array(
        [[0.0, -w[2], w[1], v[0]], [w[2], 0.0, -w[0], v[1]], [-w[1], w[0], 0.0, v[2]], [0.0, 0.0, 0.0, 0.0]]
    )


def vee(X: np.ndarray) -> np.ndarray:
    """se(3) matrix (4x4) -> ``(omega, v)`` (6,). Reads the skew part's lower triangle."""
    return np.array([X[2, 1], X[0, 2], X[1, 0], X[0, 3], X[1, 3], X[2, 3]])


def proj_se3(M: np.ndarray) -> np.ndarray:
    """Frobenius-nearest element of se(3) to an arbitrary 4x4 matrix: skew part of the 3x3 block,
    the top-right column kept, the bottom row zeroed."""
    P = np.zeros((4, 4))
    P[:3, :3] = 0.5 * (M[:3, :3] - M[:3, :3].T)
    P[:3, 3] = M[:3, 3]
    return P


def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (3,) rad -> rotation matrix (3x3)."""
    r = np.asarray(r, float)
    th = np.linalg.norm(r)
    if th < 1e-12:
        return np.eye(3) + _skew(r)
    k = _skew(r / th)
    return np.eye(3) + np.sin(th) * k + (1.0 - np.cos(th)) * (k @ k)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3x3) -> rotation vector (3,) rad, robust near 0 and pi."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return 0.5 * w
    if np.pi - th < 1e-4:
        # axis from the symmetric part: R = 2 k k^T - I near pi
        B = (R + np.eye(3)) / 2.0
        k = np.sqrt(np.clip(np.diag(B), 0.0, None))
        i = int(np.argmax(k))
        k = B[i] / k[i]
        k /= np.linalg.norm(k)
        if np.dot(w, k) < 0:
            k = -k
        return th * k
    return th / (2.0 * np.sin(th)) * w


def _skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def log_se3(T: np.ndarray) -> np.ndarray:
    """Matrix log of a pose (4x4) -> twist ``(omega, v)`` (6,)."""
    w = matrix_to_rotvec(T[:3, :3])
    th = np.linalg.norm(w)
    W = _skew(w)
    if th < 1e-4:  # series: (1 - cos th) underflows for tiny th
        Vinv = np.eye(3) - 0.5 * W + (W @ W) / 12.0
    else:
        Vinv = (
            np.eye(3)
            - 0.5 * W
            + (1.0 / th**2) * (1.0 - (th * np.sin(th)) / (2.0 * (1.0 - np.cos(th)))) * (W @ W)
        )
    return np.concatenate([w, Vinv @ T[:3, 3]])


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Twist ``(omega, v)`` (6,) -> pose (4x4)."""
    w, v = np.asarray(xi[:3], float), np.asarray(xi[3:], float)
    th = np.linalg.norm(w)
    R = rotvec_to_matrix(w)
    W = _skew(w)
    if th < 1e-4:  # series, as in log_se3
        V = np.eye(3) + 0.5 * W + (W @ W) / 6.0
    else:
        V = np.eye(3) + ((1 - np.cos(th)) / th**2) * W + ((th - np.sin(th)) / th**3) * (W @ W)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, V @ v
    return T


def pose_to_rtde(T: np.ndarray) -> np.ndarray:
    """Pose (4x4) -> ur_rtde TCP pose ``(x, y, z, rx, ry, rz)`` (m, rotation vector rad)."""
    return np.concatenate([T[:3, 3], matrix_to_rotvec(T[:3, :3])])


def rtde_to_pose(p: np.ndarray) -> np.ndarray:
    """ur_rtde pose ``(x, y, z, rx, ry, rz)`` -> 4x4."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotvec_to_matrix(p[3:]), p[:3]
    return T
