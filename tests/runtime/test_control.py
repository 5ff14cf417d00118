import numpy as np
import pytest

from lyrn_runtime.control import (
    ControlConfig,
    blend_q,
    clamp_acceleration,
    clamp_velocity,
    command,
    decay,
    momentum,
)
from lyrn_runtime.kinematics import QD_MAX, QDD_MAX


def test_momentum_equation():
    prev, u = np.arange(6.0), np.ones(6)
    assert np.allclose(momentum(prev, u, 0.6), 0.6 * prev + 0.4 * u)
    assert np.allclose(momentum(prev, u, 0.0), u)


def test_clamps():
    qd = np.array([10.0, -10.0, 1.0, 0.0, 3.2, -3.0])
    assert np.allclose(clamp_velocity(qd, QD_MAX), [3.15, -3.15, 1.0, 0.0, 3.15, -3.0])
    out = clamp_acceleration(np.full(6, 2.0), np.zeros(6), QDD_MAX, 0.02)
    assert np.allclose(out, QDD_MAX * 0.02)
    assert np.allclose(clamp_acceleration(np.full(6, 0.1), np.zeros(6), QDD_MAX, 0.02), 0.1)


def test_decay_to_zero():
    qd = np.full(6, 1.0)
    for _ in range(30):
        qd = decay(qd, 0.5, 1e-3)
    assert np.all(qd == 0.0)


def test_command_no_target_decays_and_stays_bounded():
    cfg = ControlConfig()
    qd, ub = np.zeros(6), np.zeros(6)
    for _ in range(20):
        qd_new, ub = command(np.full(6, 5.0), ub, qd, cfg)
        assert np.all(np.abs(qd_new) <= cfg.qd_max + 1e-12)
        assert np.all(np.abs(qd_new - qd) <= cfg.qdd_max * cfg.dt + 1e-12)
        qd = qd_new
    for _ in range(200):
        qd, ub = command(None, ub, qd, cfg)
    assert np.all(qd == 0.0)


@pytest.mark.parametrize(
    "kw",
    [
        dict(eta=1.0),
        dict(gain=0.0),
        dict(qd_max=np.full(6, 4.0)),
        dict(dt=0.0),
        dict(k_converged=0),
        dict(decay=1.0),
        dict(qdd_max=-1.0),
        dict(q_weight=0.0),
        dict(q_weight=1.5),
        dict(q_weight=float("nan")),
        dict(q_reset=0.0),
    ],
)
def test_config_validation(kw):
    with pytest.raises(ValueError):
        ControlConfig(**kw)


def test_blocked_is_a_following_error_test():
    from lyrn_runtime.control import blocked

    cfg = ControlConfig(stall_frames=25)  # stall_commanded 0.1 rad, stall_follow 0.25
    c = np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.05])  # rad commanded over the window
    assert blocked(np.zeros(6), c, cfg)  # pushed, did not move
    assert blocked(0.2 * c, c, cfg)  # covered a fifth of it
    assert not blocked(0.9 * c, c, cfg)  # followed
    assert blocked(np.array([0.0, 0.3, 0.2, 0.0, 0.0, 0.0]), c, cfg)  # moved, but not where commanded
    assert not blocked(np.zeros(6), np.full(6, 0.09), cfg)  # small commands (a slow approach): no verdict
    # a dither: large commands that cancel out over the window sum to a small commanded displacement
    dither = sum(((-1) ** k) * np.full(6, 1.0) * 0.02 for k in range(25))
    assert not blocked(np.zeros(6), dither, cfg)


def test_no_descent_removes_only_the_downward_tcp_velocity():
    """Against finite differences of the forward kinematics (not the Jacobian the function uses)."""
    from lyrn_runtime.control import no_descent
    from lyrn_runtime.kinematics import T_FLANGE_TCP, forward_kinematics
    from lyrn_runtime.se3 import matrix_to_rotvec

    cfg = ControlConfig(qdd_max=np.full(6, 1e6))
    q = np.array([0.3, -1.3, 1.6, -1.9, -1.57, 0.2])
    h = 1e-6

    def twist(qd):  # base-frame (v (3,) m/s, omega (3,) rad/s) of the tcp by finite differences
        T0, T1 = forward_kinematics(q, T_FLANGE_TCP), forward_kinematics(q + h * qd, T_FLANGE_TCP)
        return (T1[:3, 3] - T0[:3, 3]) / h, matrix_to_rotvec(T1[:3, :3] @ T0[:3, :3].T) / h

    rng = np.random.default_rng(3)
    n_down = 0
    for _ in range(20):
        qd = rng.normal(0.0, 0.3, 6)
        v0, w0 = twist(qd)
        out = no_descent(qd, q, T_FLANGE_TCP, qd, cfg)
        v1, w1 = twist(out)
        if v0[2] < 0:
            n_down += 1
            np.testing.assert_allclose(v1, [v0[0], v0[1], 0.0], atol=1e-5)
        else:
            np.testing.assert_allclose(out, qd, atol=1e-12)
        np.testing.assert_allclose(w1, w0, atol=1e-5)
    assert 0 < n_down < 20
    # the acceleration clamp is against qd_prev
    slow = ControlConfig()
    out = no_descent(np.full(6, 1.0), q, T_FLANGE_TCP, np.zeros(6), slow, 0.02)
    assert np.all(np.abs(out) <= slow.qdd_max * 0.02 + 1e-12)


def test_blend_q_moves_with_the_command_then_towards_the_reading():
    q0 = np.array([0.1, -1.2, 1.5, -1.9, -1.57, 0.3])
    qd = np.array([0.5, -0.2, 0.0, 0.1, 0.0, -0.3])
    read = q0 + qd * 0.02 + np.array([0.01, 0.0, -0.02, 0.0, 0.005, 0.0])
    assert np.array_equal(blend_q(None, read, qd, 0.02, 0.3, 0.2), read)  # no estimate yet
    assert np.array_equal(blend_q(q0, read, qd, 0.02, 1.0, 0.2), read)  # weight 1: the reading
    pred = q0 + qd * 0.02
    assert np.allclose(blend_q(q0, read, qd, 0.02, 0.3, 0.2), 0.7 * pred + 0.3 * read, atol=1e-15)
    far = read + np.array([0.0, 0.0, 0.0, 0.25, 0.0, 0.0])
    assert np.array_equal(blend_q(q0, far, qd, 0.02, 0.3, 0.2), far)  # a jump restarts the estimate
    # an arm that follows its command exactly: the estimate is the reading, without lag
    est, q = q0.copy(), q0.copy()
    for _ in range(200):
        q = q + qd * 0.02
        est = blend_q(est, q, qd, 0.02, 0.2, 0.2)
    assert np.allclose(est, q, atol=1e-12)


def test_blend_q_at_rest_has_the_first_order_filters_noise():
    """Readings at rest with N(0, s) noise: the estimate's std is s * sqrt(w / (2 - w)) (the stationary
    variance of x_k = (1 - w) x_{k-1} + w n_k)."""
    rng = np.random.default_rng(0)
    s, w, q0 = 0.02, 0.2, np.zeros(6)
    est, out = None, []
    for _ in range(40000):
        est = blend_q(est, q0 + rng.normal(0.0, s, 6), np.zeros(6), 0.02, w, 0.2)
        out.append(est)
    std = np.array(out[1000:]).std(axis=0)
    assert np.allclose(std, s * np.sqrt(w / (2 - w)), rtol=0.06)
