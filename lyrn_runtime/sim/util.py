"""Small conversions between 4x4 poses and PyBullet's (position, quaternion xyzw)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def matrix_to_quat(R: np.ndarray) -> list:
    """Quaternion (x, y, z, w) of a 3x3 rotation."""
    return Rotation.from_matrix(np.asarray(R, float)).as_quat().tolist()


def quat_to_matrix(quat) -> np.ndarray:
    return Rotation.from_quat(np.asarray(quat, float)).as_matrix()


def pose_to_pq(T: np.ndarray) -> tuple[list, list]:
    T = np.asarray(T, float)
    return T[:3, 3].tolist(), matrix_to_quat(T[:3, :3])


def pq_to_pose(pos, quat) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(quat)
    T[:3, 3] = pos
    return T
