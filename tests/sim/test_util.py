import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lyrn_runtime.sim.util import matrix_to_quat, pq_to_pose, quat_to_matrix


def test_quat_to_matrix_against_scipy(rng):
    worst = 0.0
    for i in range(2000):
        q = rng.normal(size=4)
        if i % 2:  # PyBullet's quaternions are unit; an unnormalised one is normalised first
            q /= np.linalg.norm(q)
        R = quat_to_matrix(q)
        worst = max(worst, float(np.abs(R - Rotation.from_quat(q).as_matrix()).max()))
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) > 0
    assert worst < 1e-15, worst


def test_round_trip_and_bad_quaternions(rng):
    R = Rotation.random(random_state=3).as_matrix()
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-15)
    T = pq_to_pose([0.1, 0.2, 0.3], matrix_to_quat(R))
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.2, 0.3])
    for bad in ([0, 0, 0, 0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 1]):
        with pytest.raises(ValueError, match="quaternion"):
            quat_to_matrix(bad)
