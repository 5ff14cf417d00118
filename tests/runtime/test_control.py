import numpy as np
import pytest

from lyrn_runtime.control import ControlConfig, clamp_acceleration, clamp_velocity, command, decay, momentum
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
    ],
)
def test_config_validation(kw):
    with pytest.raises(ValueError):
        ControlConfig(**kw)
