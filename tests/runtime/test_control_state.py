"""The per-reach control state: the no-target decay and the confirmation of a target from rest."""

import numpy as np

from lyrn_runtime.control import ControlConfig, command
from lyrn_runtime.control_state import ControlState

U = np.array([1.5, -1.0, 0.5, 0.0, 0.2, -0.3])  # rad/s, a far target's u_hat


def test_no_target_command_never_grows_after_a_clamped_ramp():
    """A momentum state ahead of the acceleration-clamped command must not keep the command rising once
    the target is gone (the state alone decayed 1.2 -> 0.6 while the command was 0.9: 0.9 -> 1.18)."""
    cfg = ControlConfig(eta=0.6)
    qd, ub = np.zeros(6), np.zeros(6)
    for _ in range(3):
        qd, ub = command(U, ub, qd, cfg)
    assert np.max(np.abs(qd)) > 0.5  # ramping, clamped at qdd_max * dt per step
    prev = np.abs(qd)
    for _ in range(30):
        qd, ub = command(None, ub, qd, cfg)
        assert np.all(np.abs(qd) <= prev + 1e-12)  # per joint, never above the last command
        assert np.all(qd * np.sign(U) >= -1e-12)  # and never reversed
        prev = np.abs(qd)
    assert np.all(qd == 0.0)


def test_no_target_decay_follows_the_factor_below_the_acceleration_bound():
    cfg = ControlConfig(eta=0.6, decay=0.5)
    qd_prev = np.full(6, 0.2)  # 0.1 rad/s off in one step is within qdd_max * dt = 0.3
    qd, _ = command(None, np.full(6, 0.5), qd_prev, cfg)
    assert np.allclose(qd, 0.1)


def _run(state: ControlState, targets: list[bool]) -> list[str]:
    return [str(state.advance(U if t else None, 0.2, 0.02).status) for t in targets]


def test_an_arm_at_rest_starts_only_on_a_confirmed_target():
    st = ControlState(ControlConfig(confirm_frames=4))
    # a phantom of 3 frames never moves the arm
    assert _run(st, [True, True, True, False]) == ["no_target"] * 4
    assert not np.any(st.qd_prev)
    # 4 frames in a row: the 4th moves
    assert _run(st, [True] * 4) == ["no_target"] * 3 + ["tracking"]
    assert np.any(st.qd_prev)


def test_a_moving_arm_follows_a_returning_target_at_once_and_reconfirms_from_rest():
    st = ControlState(ControlConfig(confirm_frames=4))
    _run(st, [True] * 6)
    # one lost frame while moving: the next target frame is followed at once
    assert _run(st, [False, True]) == ["no_target", "tracking"]
    # lost until the command has decayed to exactly zero: the arm is at rest and must confirm again
    out = _run(st, [False] * 40)
    assert set(out) == {"no_target"} and not np.any(st.qd_prev)
    assert _run(st, [True] * 4) == ["no_target"] * 3 + ["tracking"]


def test_one_confirm_frame_is_the_papers_rule():
    st = ControlState(ControlConfig(confirm_frames=1))
    assert _run(st, [True]) == ["tracking"]
