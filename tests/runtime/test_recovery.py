"""The blocked-motion recovery's windows: the progress test fires on a rim stall (small commands the arm
does not follow, V_hat flat above v_settle) and not on a slow final approach, a dither or a settled arm."""

import numpy as np
import pytest

from lyrn_runtime.control import ControlConfig, no_progress
from lyrn_runtime.recovery import MotionWindow

CFG = ControlConfig(progress_frames=50)
DT = 0.02
QD_RIM = np.array([0.045, -0.02, 0.03, 0.0, 0.0, 0.0])  # rad/s: the rim-stall command (~0.045 rad/s)


def _run(window, frames, qd, follow, V):
    q = np.zeros(6)
    fired = []
    for k in range(frames):
        fired.append(window.update(q, qd * DT if k else None, V(k)))
        q = q + follow * qd * DT
    return fired


def test_fires_on_a_rim_stall_that_the_blocked_test_misses():
    w = MotionWindow(CFG)
    fired = _run(w, 60, QD_RIM, follow=0.02, V=lambda k: 0.0056 + 1e-5 * np.sin(k))
    assert fired.index("no progress") == 50 and fired.count("blocked") == 0
    assert max(np.abs(QD_RIM)) * DT * CFG.stall_frames < CFG.stall_commanded  # why blocked stays quiet


def test_quiet_on_a_slow_final_approach_a_dither_and_a_settled_arm():
    # the arm follows its small commands and V_hat falls
    assert not any(_run(MotionWindow(CFG), 120, QD_RIM, follow=1.0, V=lambda k: 0.006 * 0.99**k))
    # V_hat falls by more than progress_drop even though the arm barely moves (the fingers slide in)
    assert not any(_run(MotionWindow(CFG), 120, QD_RIM, follow=0.02, V=lambda k: 0.006 * 0.995**k))
    # a dither: commands that cancel out
    w, q, fired = MotionWindow(CFG), np.zeros(6), []
    for k in range(120):
        fired.append(w.update(q, (-1) ** k * QD_RIM * DT if k else None, 0.0056))
    assert not any(fired)
    # below v_settle the settled-arm rule ends the reach instead
    assert not any(_run(MotionWindow(CFG), 120, QD_RIM, follow=0.0, V=lambda k: 0.5 * CFG.v_settle))
    # no target for part of the window
    gaps = _run(MotionWindow(CFG), 120, QD_RIM, follow=0.0, V=lambda k: None if k % 7 == 0 else 0.0056)
    assert not any(gaps)


def test_on_by_default_and_the_blocked_test_unchanged():
    assert ControlConfig().progress_frames == 50
    w = MotionWindow(ControlConfig())
    fired = _run(w, 40, np.full(6, 0.5), follow=0.0, V=lambda k: 0.05)
    assert fired.index("blocked") == 25


def test_no_progress_pure_and_validated():
    c = np.full(6, 0.02)
    flat = np.full(10, 0.006)
    assert no_progress(np.zeros(6), c, flat, CFG)
    assert not no_progress(c, c, flat, CFG)  # followed
    assert not no_progress(np.zeros(6), c / 10, flat, CFG)  # too small a command
    assert not no_progress(np.zeros(6), c, np.linspace(0.006, 0.004, 10), CFG)  # V falls by 1/3
    with pytest.raises(ValueError, match="progress_frames"):
        ControlConfig(progress_frames=-1)
    with pytest.raises(ValueError, match="progress_drop"):
        ControlConfig(progress_drop=1.5)


def test_the_policy_lifts_off_a_rim_stall():
    from _onnx_graphs import GRID, grid_with_targets, make_meta

    from lyrn_runtime.policy import LIFTING, Policy

    ioc, V, u = grid_with_targets([([(0, 0), (0, 1), (1, 0)], 0.0056, QD_RIM / 2.0)])  # gain 2
    q = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0])  # the arm does not move
    pol = Policy(make_meta(grid=GRID), control=ControlConfig(progress_frames=50))
    phases = []
    for _ in range(60):
        qd_sent = pol._state.qd_prev.copy()
        cmd = pol._stall_guard(pol.postprocess(ioc, V, u, dt=DT), q, qd_sent, DT)
        phases.append(cmd.phase)
    assert phases.index(LIFTING) == 50  # the 51st frame: 50 commanded displacements in the window
    off = Policy(make_meta(grid=GRID), control=ControlConfig(progress_frames=0))
    for _ in range(60):
        qd_sent = off._state.qd_prev.copy()
        assert off._stall_guard(off.postprocess(ioc, V, u, dt=DT), q, qd_sent, DT).phase is None
