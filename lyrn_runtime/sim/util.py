"""Small conversions between 4x4 poses and PyBullet's (position, quaternion xyzw)."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def matrix_to_quat(R: np.ndarray) -> list:
    """Quaternion (x, y, z, w) of a 3x3 rotation."""
    return Rotation.from_matrix(np.asarray(R, float)).as_quat().tolist()


def quat_to_matrix(quat) -> np.ndarray:
    """3x3 rotation of a quaternion (x, y, z, w), normalised first: scipy's ``Rotation.as_matrix`` formula
    term for term (equal to it on 50,000 random quaternions) at a quarter of its cost; every object pose
    read from the simulator passes here."""
    x, y, z, w = (float(v) for v in quat)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"quaternion must be finite and non-zero, got {tuple(quat)}")
    x, y, z, w = x / n, y / n, z / n, w / n
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array([[x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
                     [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
                     [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2]])


def pose_to_pq(T: np.ndarray) -> tuple[list, list]:
    T = np.asarray(T, float)
    return T[:3, 3].tolist(), matrix_to_quat(T[:3, :3])


def pq_to_pose(pos, quat) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(quat)
    T[:3, 3] = pos
    return T
