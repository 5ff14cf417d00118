import numpy as np
import pytest

from lyrn_runtime import kinematics as kin
from lyrn_runtime.se3 import exp_se3, log_se3, matrix_to_rotvec, rotvec_to_matrix, vee


def test_zero_configuration_matches_dh_table():
    T = kin.forward_kinematics(np.zeros(6))
    d1, a2, a3, d4, d5, d6 = 0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823
    # At q = 0 the arm is stretched along base x; d4 and d6 offset along -y, d5 along -z (from the DH alphas).
    np.testing.assert_allclose(T[:3, 3], [a2 + a3, -(d4 + d6), d1 - d5], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def _fd_body_jacobian(q, tcp, h=1e-6):
    T0inv = np.linalg.inv(kin.forward_kinematics(q, tcp))
    J = np.zeros((6, 6))
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        Tp, Tm = kin.forward_kinematics(q + e, tcp), kin.forward_kinematics(q - e, tcp)
        J[:, i] = vee(T0inv @ (Tp - Tm) / (2 * h))
    return J


@pytest.mark.parametrize("tcp", [None, kin.T_FLANGE_TCP])
def test_body_jacobian_against_central_differences(rng, tcp):
    worst = 0.0
    for _ in range(200):
        q = rng.uniform(-np.pi, np.pi, 6)
        worst = max(worst, np.abs(kin.body_jacobian(q, tcp) - _fd_body_jacobian(q, tcp)).max())
    assert worst < 1e-6, worst


def test_frames_equal_chained_dh_transforms_bit_for_bit(rng):
    """The vectorised frames are the per-link product written out: evaluations and the rollout's C twin
    reproduce results exactly, so a rewrite of this hot path must not move a bit."""
    for _ in range(500):
        q = rng.uniform(-2 * np.pi, 2 * np.pi, 6)
        ref = [np.eye(4)]
        for i in range(6):
            ref.append(ref[-1] @ kin.dh_transform(q[i], kin.DH_D[i], kin.DH_A[i], kin.DH_ALPHA[i]))
        frames = kin.joint_frames(q)
        assert len(frames) == 7 and all(np.array_equal(a, b) for a, b in zip(frames, ref, strict=True))
        assert np.array_equal(kin.forward_kinematics(q), ref[-1])
        J = np.empty((6, 6))
        for i in range(6):
            z, p = ref[i][:3, 2], ref[i][:3, 3]
            J[:3, i] = z
            J[3:, i] = [p[1] * z[2] - p[2] * z[1], p[2] * z[0] - p[0] * z[2], p[0] * z[1] - p[1] * z[0]]
        assert np.array_equal(kin.space_jacobian(q), J)


def test_limits_are_data():
    assert kin.QD_MAX.shape == (6,) and np.all(kin.QD_MAX == 3.15)
    assert np.all(kin.Q_MIN < kin.Q_MAX)


def test_se3_exp_log_round_trip(rng):
    for _ in range(100):
        xi = rng.normal(size=6) * [1, 1, 1, 0.3, 0.3, 0.3]
        if np.linalg.norm(xi[:3]) > 3.0:
            continue
        np.testing.assert_allclose(log_se3(exp_se3(xi)), xi, atol=1e-9)
    r = np.array([np.pi - 1e-6, 0, 0])
    np.testing.assert_allclose(
        rotvec_to_matrix(matrix_to_rotvec(rotvec_to_matrix(r))), rotvec_to_matrix(r), atol=1e-8
    )


def _sample_tool_down_pose(rng):
    """A tcp pose above the mug workspace with the tool pointing down (tilted up to ~30 deg)."""
    T = np.eye(4)
    R_down = np.diag([1.0, -1.0, -1.0])
    T[:3, :3] = rotvec_to_matrix(rng.uniform(-0.5, 0.5, 3)) @ R_down
    T[:3, 3] = [rng.uniform(-0.25, 0.25), rng.uniform(-0.7, -0.3), rng.uniform(0.08, 0.45)]
    return T


def test_ik_round_trip(rng):
    ok = 0
    for _ in range(50):
        T = _sample_tool_down_pose(rng)
        res = kin.inverse_kinematics(T, tcp=kin.T_FLANGE_TCP, rng=rng)
        if res.success:
            ok += 1
            Tq = kin.forward_kinematics(res.q, kin.T_FLANGE_TCP)
            assert np.abs(Tq[:3, 3] - T[:3, 3]).max() < 1e-4
            assert np.linalg.norm(matrix_to_rotvec(Tq[:3, :3].T @ T[:3, :3])) < 1e-3
            assert kin.elbow_up(res.q)
    assert ok >= 45, ok


def test_ik_reports_failure_for_unreachable_pose():
    T = np.eye(4)
    T[:3, 3] = [2.0, 0.0, 0.5]  # 2 m away: beyond the UR5's 0.85 m reach
    res = kin.inverse_kinematics(T, tcp=kin.T_FLANGE_TCP, cfg=kin.IKConfig(n_random_seeds=2, max_iter=60))
    assert not res.success and res.q is None


def test_bad_q_shape_raises():
    with pytest.raises(ValueError, match="shape"):
        kin.forward_kinematics(np.zeros(5))
