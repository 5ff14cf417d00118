"""The safety contract of ``Policy.step`` (its docstring): for any inputs and any sequence of them it never
raises, every command is finite and within the speed limit, a moving command changes by at most
``qdd_max * dt_nominal`` per step, and a bad step leaves no state behind. Property-based over adversarial
streams, plus each reproduction of a bad input as its own test."""

import json

import numpy as np
import pytest
from _onnx_graphs import GRID, grid_with_targets, make_meta
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lyrn_runtime.control import ControlConfig, step_period
from lyrn_runtime.kinematics import QD_MAX
from lyrn_runtime.model_meta import DIGEST_KEY, model_digest, stamp_digest
from lyrn_runtime.policy import Policy, PolicyLoadError, Status

FRAME = np.random.default_rng(0).integers(0, 256, (192, 320, 3), dtype=np.uint8)  # textured: not blank
Q = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0])
CELLS = [(0, 0), (0, 1), (1, 0)]


class FakeSession:
    """Stands in for onnxruntime: returns whatever grids the test sets."""

    def __init__(self):
        self.out = grid_with_targets([(CELLS, 0.3, np.full(6, 2.0))])

    def run(self, names, feeds):
        ioc, V, u = self.out
        return [np.asarray(ioc)[None], np.asarray(V)[None], np.asarray(u)[None]]


def fake_policy(**control) -> tuple[Policy, FakeSession]:
    pol = Policy(make_meta(grid=GRID), control=ControlConfig(**control))
    sess = FakeSession()
    pol.session, pol._out_names = sess, ["ioc", "V", "u"]
    return pol, sess


BAD_DT = [None, 0.02, 0.0, -0.02, -1.0, 1e-9, 5.0, float("nan"), float("inf"), -float("inf"), "abc", [1, 2],
          object(), 1e300, 0.05, 0.001]
BAD_Q = [Q, Q + 0.1, np.full(6, np.nan), np.full(6, 20.0), np.zeros(5), "q", None, [1, 2, 3, 4, 5, "x"],
         np.full(6, np.inf), Q.astype(np.float32), np.zeros((6, 1))]
BAD_FRAME = [FRAME, np.zeros_like(FRAME), np.zeros((10, 10, 3), np.uint8), FRAME.astype(np.float32), None,
             np.zeros((192, 320), np.uint8), "frame", np.zeros((192, 100, 3), np.uint8)]


def grids(draw_scale, nan, n_cells):
    ioc, V, u = grid_with_targets([(CELLS[:n_cells], 0.3, np.full(6, draw_scale))])
    if nan:
        u[0, 0, 0] = np.nan
    return ioc, V, u


step_inputs = st.tuples(
    st.sampled_from(range(len(BAD_FRAME))),
    st.sampled_from(range(len(BAD_Q))),
    st.sampled_from(range(len(BAD_DT))) | st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e6, 1e6, allow_nan=False),
    st.booleans(),
    st.integers(0, 3),
)


def check_contract(cmds, cfg: ControlConfig):
    prev = np.zeros(6)
    for c in cmds:
        assert np.asarray(c.qd).shape == (6,) and np.all(np.isfinite(c.qd))
        assert np.all(np.abs(c.qd) <= cfg.qd_max + 1e-12)
        if c.status in (Status.TRACKING, Status.NO_TARGET):
            assert np.all(np.abs(c.qd - prev) <= cfg.qdd_max * cfg.dt + 1e-9), (c.qd, prev, c.dt)
        else:
            assert np.all(c.qd == 0.0)
        if c.status == Status.STOPPED:
            assert c.reason
        prev = np.asarray(c.qd, float)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(step_inputs, min_size=1, max_size=40))
def test_any_stream_of_inputs_keeps_the_contract(stream):
    pol, sess = fake_policy()
    cmds = []
    for fi, qi, dti, scale, nan, n in stream:
        sess.out = grids(scale, nan, n)
        dt = BAD_DT[dti] if isinstance(dti, int) else dti
        cmds.append(pol.step(BAD_FRAME[fi], BAD_Q[qi], dt))
    check_contract(cmds, pol.control)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from(range(len(BAD_DT))), min_size=1, max_size=10))
def test_a_bad_step_leaves_no_state(bad):
    """Good steps after any run of bad-dt or bad-q steps give exactly what a policy that saw only the
    nominal dt would give, once both stopped or matched (no poisoned momentum)."""
    pol, _ = fake_policy()
    for i in bad:
        pol.step(FRAME, np.full(6, np.nan), BAD_DT[i])  # stops: clears the state
    ref, _ = fake_policy()
    for _ in range(10):
        a, b = pol.step(FRAME, Q, 0.02), ref.step(FRAME, Q, 0.02)
        np.testing.assert_array_equal(a.qd, b.qd)


def test_negative_dt_cannot_exceed_the_speed_limit():
    pol, _ = fake_policy(stall_frames=0, progress_frames=0)  # no lift takes over the reason
    cmds = [pol.step(FRAME, Q, -0.02) for _ in range(100)]
    check_contract(cmds, pol.control)
    assert max(float(np.max(np.abs(c.qd))) for c in cmds) <= QD_MAX[0]
    assert all(c.dt == pol.control.dt and "dt replaced" in c.reason for c in cmds)


def test_one_nan_dt_does_not_poison_later_steps():
    pol, _ = fake_policy()
    pol.step(FRAME, Q, 0.02)
    pol.step(FRAME, Q, float("nan"))
    later = [pol.step(FRAME, Q, 0.02) for _ in range(20)]
    assert all(np.all(np.isfinite(c.qd)) and c.status == Status.TRACKING for c in later)


def test_zero_dt_still_decays_without_a_target():
    pol, sess = fake_policy()
    for _ in range(30):
        pol.step(FRAME, Q, 0.02)
    assert np.max(np.abs(pol.step(FRAME, Q, 0.02).qd)) > 1.0
    sess.out = grid_with_targets([])  # nothing above the threshold (a black frame)
    cmds = [pol.step(FRAME, Q, 0.0) for _ in range(50)]
    assert all(c.status == Status.NO_TARGET for c in cmds)
    assert np.all(cmds[-1].qd == 0.0)


@pytest.mark.parametrize("dt", [float("inf"), 1.0, 10.0])
def test_a_long_or_infinite_dt_keeps_the_acceleration_bound(dt):
    pol, _ = fake_policy()
    c = pol.step(FRAME, Q, dt)
    assert np.all(np.abs(c.qd) <= pol.control.qdd_max * pol.control.dt + 1e-12)


def test_non_numeric_dt_does_not_raise():
    pol, _ = fake_policy()
    for dt in ("abc", [0.02], object(), b"x"):
        assert pol.step(FRAME, Q, dt).status == Status.TRACKING


def test_step_period_rule():
    cfg = ControlConfig()
    assert step_period(None, cfg) == (cfg.dt, False)
    assert step_period(0.033, cfg) == (0.033, False)
    for bad in (0.0, -1.0, float("nan"), float("inf"), 2.0, "x", 1e-5):
        assert step_period(bad, cfg) == (cfg.dt, True)


def test_q_outside_the_joint_range_stops():
    pol, _ = fake_policy()
    c = pol.step(FRAME, np.array([20.0, 0, 0, 0, 0, 0]), 0.02)
    assert c.status == Status.STOPPED and "joint range" in c.reason and np.all(c.qd == 0)


def test_an_internal_error_stops_instead_of_raising(monkeypatch):
    pol, _ = fake_policy()
    pol.step(FRAME, Q, 0.02)
    monkeypatch.setattr(pol, "postprocess", lambda *a, **k: 1 / 0)
    c = pol.step(FRAME, Q, 0.02)
    assert c.status == Status.STOPPED and "internal error: ZeroDivisionError" in c.reason


def test_a_non_finite_command_stops(monkeypatch):
    from lyrn_runtime import control_state

    pol, _ = fake_policy()
    monkeypatch.setattr(control_state, "command", lambda *a, **k: (np.full(6, np.nan), np.zeros(6)))
    c = pol.step(FRAME, Q, 0.02)
    assert c.status == Status.STOPPED and "non-finite" in c.reason


def test_status_is_a_str_enum():
    assert Status.TRACKING == "tracking" and f"{Status.STOPPED}" == "stopped"
    assert json.dumps({"s": Status.NO_TARGET}) == '{"s": "no_target"}'


# --- the model file --------------------------------------------------------------------------------------
def test_digest_is_stamped_and_verified(const_model, tmp_path):
    ioc, V, u = grid_with_targets([(CELLS, 0.3, np.zeros(6))])
    path = const_model(ioc, V, u)
    data = path.read_bytes()
    assert DIGEST_KEY.encode() in data and model_digest(stamp_digest(data)) == model_digest(data)
    Policy.load(path, threads=1)
    # a flipped bit in the weights (the constant grids) fails to load
    i = data.index(np.float32(0.9).tobytes())
    bad = bytearray(data)
    bad[i] ^= 0x01
    (tmp_path / "flipped.onnx").write_bytes(bytes(bad))
    with pytest.raises(PolicyLoadError, match="does not match"):
        Policy.load(tmp_path / "flipped.onnx", threads=1)
    # an unstamped model is refused
    from _onnx_graphs import const_model_bytes

    raw = const_model_bytes(ioc, V, u)
    import onnx

    m = onnx.load_from_string(raw)
    keep = [(p.key, p.value) for p in m.metadata_props if p.key != DIGEST_KEY]
    del m.metadata_props[:]
    for k, v in keep:
        m.metadata_props.add(key=k, value=v)
    (tmp_path / "plain.onnx").write_bytes(m.SerializeToString())
    with pytest.raises(PolicyLoadError, match="lacks lyrn.model_sha256"):
        Policy.load(tmp_path / "plain.onnx", threads=1)


@pytest.mark.parametrize(
    "key,value,match",
    [
        ("lyrn.T_flange_tcp", json.dumps(np.full((4, 4), np.nan).tolist()), "finite"),
        ("lyrn.T_flange_tcp", json.dumps(np.diag([2.0, 2.0, 2.0, 1.0]).tolist()), "orthonormal"),
        ("lyrn.T_flange_tcp", json.dumps(np.diag([1.0, 1.0, -1.0, 1.0]).tolist()), "determinant"),
        ("lyrn.crop", "[1000, 0, 768, 768]", "does not lie inside"),
        ("lyrn.crop", "[true, 0, 768, 768]", "integers"),
        ("lyrn.resize", "INTER_CUBIC", "lyrn.resize"),
        ("lyrn.grid", "0", "lyrn.grid"),
        ("lyrn.ioc_threshold", "nan", "ioc_threshold"),
    ],
)
def test_invalid_metadata_is_refused(const_model, key, value, match):
    ioc, V, u = grid_with_targets([(CELLS, 0.3, np.zeros(6))])
    props = make_meta().to_props()
    props[key] = value
    with pytest.raises(PolicyLoadError, match=match):
        Policy.load(const_model(ioc, V, u, props=props), threads=1)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.tuples(st.integers(0, 3), st.floats(-3.0, 3.0), st.sampled_from([Q, Q + 0.02, Q - 0.05])),
             min_size=1, max_size=60),
    st.integers(1, 6), st.sampled_from([0, 2]), st.sampled_from([0, 3]), st.floats(0.0, 0.95),
    st.sampled_from([0, 5]),
)
def test_without_a_target_no_joint_speeds_up_under_any_settings(stream, confirm, evidence, start, eta, stall):
    """Whatever the momentum, the confirmation, the evidence rules and the lift recovery (a short stall
    window that fires on a still q): a ``no_target`` command is never faster than the last one on any joint,
    never reverses it, and the stream keeps the contract."""
    pol, sess = fake_policy(confirm_frames=confirm, evidence_cells=evidence, start_cells=start,
                            evidence_ioc=0.5, eta=eta, stall_frames=stall, progress_frames=0)
    cmds, prev = [], np.zeros(6)
    for n, scale, q in stream:
        sess.out = grids(scale, False, n)  # n = 0: no cell, no target
        c = pol.step(FRAME, q, 0.02)
        if c.status == Status.NO_TARGET:
            assert np.all(np.abs(c.qd) <= np.abs(prev) + 1e-12), (c.qd, prev)
            assert np.all(c.qd * prev >= 0.0)
        cmds.append(c)
        prev = np.asarray(c.qd, float)
    check_contract(cmds, pol.control)


def _cluster(n_cells: int, ioc: float = 0.95):
    """One target of ``n_cells`` adjacent cells at IoC ``ioc`` (the rest 0.1), V 0.3, u 0.5 rad/s."""
    cells = [(r, c) for r in range(2) for c in range(3)][:n_cells]
    grid_ioc, V, u = grid_with_targets([(cells, 0.3, np.full(6, 0.5))])
    grid_ioc[grid_ioc > 0.5] = ioc
    return grid_ioc, V, u


def test_start_cells_hold_an_arm_at_rest_and_not_a_moving_one():
    """``start_cells``: at rest, a followed cluster with fewer confident cells is no target; once the arm
    moves, the same cluster is followed. ``evidence_cells`` asks the same on every frame."""
    pol, sess = fake_policy(start_cells=3, eta=0.0, stall_frames=0, progress_frames=0)
    sess.out = _cluster(2)
    c = pol.step(FRAME, Q, 0.02)
    assert c.status == Status.NO_TARGET and "fewer than 3 cells" in c.reason
    assert np.all(c.qd == 0.0)
    sess.out = _cluster(4, ioc=0.85)  # four kept cells, none at evidence_ioc
    assert pol.step(FRAME, Q, 0.02).status == Status.NO_TARGET
    sess.out = _cluster(3)
    c = pol.step(FRAME, Q, 0.02)
    assert c.status == Status.TRACKING and np.any(c.qd != 0.0)
    sess.out = _cluster(2)  # moving: followed at once
    c = pol.step(FRAME, Q, 0.02)
    assert c.status == Status.TRACKING and np.any(c.qd != 0.0)

    every, sess = fake_policy(evidence_cells=3, eta=0.0, stall_frames=0, progress_frames=0)
    sess.out = _cluster(3)
    assert every.step(FRAME, Q, 0.02).status == Status.TRACKING
    sess.out = _cluster(2)
    assert every.step(FRAME, Q, 0.02).status == Status.NO_TARGET


def test_start_cells_is_checked():
    with pytest.raises(ValueError, match="start_cells"):
        ControlConfig(start_cells=-1)
    with pytest.raises(ValueError, match="start_cells"):
        ControlConfig(start_cells=2.5)


class CountingSession(FakeSession):
    def __init__(self):
        super().__init__()
        self.runs = 0

    def run(self, names, feeds):
        self.runs += 1
        return super().run(names, feeds)


@pytest.mark.parametrize("blank", [np.zeros((192, 320, 3), np.uint8), np.full((192, 320, 3), 200, np.uint8),
                                   np.random.default_rng(1).normal(40, 1.0, (192, 320, 3)).astype(np.uint8)])
def test_a_blank_frame_is_no_target_without_inference(blank):
    """``blank_std``: a black, a saturated and a flat noisy frame (deviation ~1 level) are no target; the
    network is not run and a moving command decays; with the rule off the network answers the same frame."""
    pol, _ = fake_policy(eta=0.0, stall_frames=0, progress_frames=0)
    sess = CountingSession()
    pol.session = sess
    moving = pol.step(FRAME, Q, 0.02)
    assert moving.status == Status.TRACKING and sess.runs == 1
    c = pol.step(blank, Q, 0.02)
    assert c.status == Status.NO_TARGET and "blank frame" in c.reason and sess.runs == 1
    assert np.all(np.abs(c.qd) <= np.abs(moving.qd)) and np.any(c.qd != 0.0)  # decays, not a jump to zero

    off, _ = fake_policy(eta=0.0, stall_frames=0, progress_frames=0, blank_std=0.0)
    off.session = CountingSession()
    assert off.step(blank, Q, 0.02).status == Status.TRACKING and off.session.runs == 1


def test_a_dim_frame_is_not_blank():
    """A dark low-contrast frame with scene-scale structure (deviation ~7 levels, the dimmest simulated
    crops'; pixel-scale noise would be averaged away by the resize) is run."""
    x = np.arange(320)[None, :, None]
    dim = np.broadcast_to(30 + 10 * np.sin(2 * np.pi * x / 40), (192, 320, 3)).astype(np.uint8)
    pol, _ = fake_policy(eta=0.0, stall_frames=0, progress_frames=0)
    assert pol.step(dim, Q, 0.02).status == Status.TRACKING


def test_blank_std_is_checked():
    for bad in (-1.0, float("nan"), 200.0, "3"):
        with pytest.raises(ValueError, match="blank_std"):
            ControlConfig(blank_std=bad)


class FeedSession(FakeSession):
    def __init__(self):
        super().__init__()
        self.q = []

    def run(self, names, feeds):
        self.q.append(np.asarray(feeds["q"], float).reshape(6).copy())
        return super().run(names, feeds)


def test_the_network_reads_the_blended_joints_only_when_asked():
    """``q_weight``: 1 (default) feeds every reading as it is; 0.5 feeds the prediction from the last
    command halfway to the reading; a stop restarts the estimate from the next reading."""
    noisy = Q + np.array([0.01, -0.01, 0.0, 0.0, 0.0, 0.0])
    for w in (1.0, 0.5):
        pol, _ = fake_policy(eta=0.0, stall_frames=0, progress_frames=0, q_weight=w)
        pol.session = sess = FeedSession()
        first = pol.step(FRAME, Q, 0.02)
        pol.step(FRAME, noisy, 0.02)
        want = noisy if w == 1.0 else 0.5 * (Q + first.qd * 0.02) + 0.5 * noisy
        assert np.allclose(sess.q[0], Q, atol=1e-6) and np.allclose(sess.q[1], want, atol=1e-6)
        assert pol.step(FRAME, np.full(6, np.nan), 0.02).status == Status.STOPPED
        pol.step(FRAME, noisy, 0.02)
        assert np.allclose(sess.q[2], noisy, atol=1e-6)  # restarted at the reading


def test_q_weight_is_checked():
    for bad in (0.0, -0.1, 1.01, "0.5"):
        with pytest.raises(ValueError, match="q_weight"):
            ControlConfig(q_weight=bad)
