import numpy as np
import pytest
from _onnx_graphs import GRID, grid_with_targets, make_meta

from lyrn_runtime.control import ControlConfig
from lyrn_runtime.policy import REQUIRED_KEYS, ModelMeta, Policy, PolicyLoadError, keep_target, select_target
from lyrn_runtime.selection import confidence_rank

# 0.25 scale of the 1280x768 camera; textured, since a blank frame is no target (ControlConfig.blank_std)
FRAME = np.random.default_rng(0).integers(0, 256, (192, 320, 3), dtype=np.uint8)
Q = np.zeros(6)
U_A, U_B = np.array([0.5, 0, 0, 0, 0, 0]), np.array([0, -0.5, 0, 0, 0, 0])
TWO = [([(0, 0), (0, 1), (1, 0)], 0.4, U_A), ([(3, 3), (3, 2), (2, 3)], 0.1, U_B)]


def test_select_min_v_cluster_and_threshold():
    ioc, V, u = grid_with_targets(TWO)
    ioc[2, 0], V[2, 0] = 0.6, -10.0  # exactly at the threshold: not kept
    sel = select_target(ioc, V, u, 0.6)
    assert sel.cells.shape == (6, 2) and sel.cluster_V.size == 2
    assert np.isclose(sel.cluster_V[sel.chosen], 0.1) and np.allclose(sel.cluster_u[sel.chosen], U_B)


def test_centroids_are_the_mean_cell_of_each_cluster():
    sel = select_target(*grid_with_targets(TWO), 0.6)
    a, b = 1 - sel.chosen, sel.chosen  # cluster of U_A, cluster of U_B
    np.testing.assert_allclose(sel.centroids[a], [1 / 3, 1 / 3])
    np.testing.assert_allclose(sel.centroids[b], [8 / 3, 8 / 3])


def test_position_weight_separates_adjacent_mugs_with_equal_outputs():
    """Two touching 2x3 patches whose (V, u) scatter about the same values: the paper's 7-vector mixes
    their cells in one cluster; with the cell position added, no cluster holds cells of both."""
    left = [(r, c) for r in range(2) for c in range(3)]
    right = [(r, c) for r in range(2) for c in range(3, 6)]
    ioc, V, u = grid_with_targets([(left, 0.05, U_A), (right, 0.05, U_A)], S=8)
    rng = np.random.default_rng(0)
    V[:2, :6] += rng.normal(0, 0.002, (2, 6))
    u[:2, :6] += rng.normal(0, 0.01, (2, 6, 6))

    def mixed(sel):
        side = sel.cells[:, 1] >= 3
        return any(len(set(side[sel.labels == k])) > 1 for k in range(sel.cluster_V.size))

    assert mixed(select_target(ioc, V, u, 0.6))
    sel = select_target(ioc, V, u, 0.6, position_weight=0.3)
    assert not mixed(sel)
    # the means are of (V, u), not of the appended position
    cells = sel.cells[sel.labels == sel.chosen]
    np.testing.assert_allclose(sel.cluster_u[sel.chosen], u[cells[:, 0], cells[:, 1]].mean(0))
    with pytest.raises(ValueError, match="cluster_position_weight"):
        ControlConfig(cluster_position_weight=-1)


def test_a_clustering_that_does_not_converge_is_retried_at_a_higher_damping():
    """44 kept cells of three mugs (V, u recorded from a closed-loop frame) on which affinity propagation
    oscillates at the policy's damping: the last iteration's 22 exemplars would fragment the mugs. The
    retry at AP_RETRY_DAMPING converges to scikit-learn's 3 clusters at that damping."""
    import warnings
    from pathlib import Path

    from sklearn.cluster import AffinityPropagation

    from lyrn_runtime.cluster import affinity_propagation_result
    from lyrn_runtime.selection import AP_DAMPING, AP_MAX_ITER, AP_RETRY_DAMPING

    X = np.load(Path(__file__).parent / "fixtures" / "ap_oscillating_cells.npy")  # (44, 7): V, u
    first = affinity_propagation_result(X, damping=AP_DAMPING, max_iter=AP_MAX_ITER)
    assert not first.converged and len(first.exemplars) == 22
    S = 8
    ioc, V, u = np.zeros((S, S)), np.zeros((S, S)), np.zeros((S, S, 6))
    rows, cols = np.divmod(np.arange(len(X)), S)
    ioc[rows, cols], V[rows, cols], u[rows, cols] = 0.9, X[:, 0], X[:, 1:]
    without = select_target(ioc, V, u, 0.6, retry_damping=None)
    assert without.cluster_V.size == 22
    sel = select_target(ioc, V, u, 0.6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # scikit-learn warns when it does not converge
        ref = AffinityPropagation(damping=AP_RETRY_DAMPING, max_iter=AP_MAX_ITER, random_state=0).fit(X)
    assert sel.cluster_V.size == len(ref.cluster_centers_indices_) == 3
    same = sel.labels[:, None] == sel.labels[None, :]
    np.testing.assert_array_equal(same, ref.labels_[:, None] == ref.labels_[None, :])  # the same partition
    # a frame that converges at the first damping is not clustered again
    easy = select_target(*grid_with_targets(TWO), 0.6, retry_damping=0.95)
    ref2 = select_target(*grid_with_targets(TWO), 0.6, retry_damping=None)
    np.testing.assert_array_equal(easy.labels, ref2.labels)


def test_preference_scale_splits_more_and_is_validated():
    """Two groups of cells with slightly different outputs: the median preference merges them, a smaller
    preference scale splits them; the scale reaches affinity propagation through the Policy's config."""
    A = [(r, c) for r in range(2) for c in range(3)]
    B = [(r, c) for r in range(2) for c in range(3, 6)]
    far = [(6, 6), (6, 7), (7, 6), (7, 7)]
    U_far = -U_A
    ioc, V, u = grid_with_targets([(A, 0.05, U_A), (B, 0.053, U_A * 1.01), (far, 0.5, U_far)], S=8)
    n_default = select_target(ioc, V, u, 0.6).cluster_V.size
    n_split = select_target(ioc, V, u, 0.6, preference_scale=0.1).cluster_V.size
    assert n_default == 2 and n_split == 3
    pol = Policy(make_meta(grid=8), control=ControlConfig(cluster_preference_scale=0.1))
    assert pol.postprocess(ioc, V, u).clusters == n_split
    with pytest.raises(ValueError, match="cluster_preference_scale"):
        ControlConfig(cluster_preference_scale=-0.5)


def test_keep_target_rule():
    V, C = np.array([0.10, 0.11, 0.30]), np.array([[0.0, 0.0], [5.0, 5.0], [9.0, 9.0]])
    assert keep_target(V, C, None, 1.5, 0.2, 0.0) == 0  # nothing followed yet: min V
    assert keep_target(V, C, np.array([5.5, 4.5]), 1.5, 0.2, 0.0) == 1  # 0.11 <= 0.10 * 1.2
    assert keep_target(V, C, np.array([5.5, 4.5]), 1.5, 0.05, 0.0) == 0  # 0.11 > 0.105: switch
    assert keep_target(V, C, np.array([5.5, 4.5]), 1.5, 0.0, 0.011) == 1  # absolute margin
    assert keep_target(V, C, np.array([7.0, 7.0]), 1.5, 5.0, 0.0) == 0  # nothing near the last target
    assert keep_target(V, C, np.array([9.0, 9.0]), 1.5, 1.0, 0.0) == 0  # 0.30 > 0.20: switch
    Vn = np.array([-0.002, 0.001])  # |V_min|: a negative minimum still widens the band
    assert keep_target(Vn, C[:2], np.array([5.0, 5.0]), 1.5, 1.0, 0.001) == 1


def test_policy_hysteresis_keeps_the_followed_mug_until_the_other_is_clearly_better():
    """Two mugs at V 0.10 and 0.11 swap their order frame to frame: the paper's rule (both off) dithers,
    hysteresis stays on the first one; when the other drops well below, it switches."""
    A, B = [(0, 0), (0, 1), (1, 0)], [(3, 3), (3, 2), (2, 3)]
    f1 = grid_with_targets([(A, 0.100, U_A), (B, 0.104, U_B)])
    f2 = grid_with_targets([(A, 0.104, U_A), (B, 0.100, U_B)])
    far = grid_with_targets([(A, 0.104, U_A), (B, 0.02, U_B)])
    base = dict(eta=0.0, gain=1.0, qdd_max=np.full(6, 1000.0))
    paper = Policy(make_meta(grid=GRID), control=ControlConfig(**base, switch_ratio=0.0, switch_margin=0.0))
    hyst = Policy(make_meta(grid=GRID), control=ControlConfig(**base))  # the default: hysteresis on
    followed = {"paper": [], "hyst": []}
    for f in (f1, f2, f1, f2):
        for name, pol in (("paper", paper), ("hyst", hyst)):
            c = pol.postprocess(*f)
            followed[name].append("A" if c.qd[0] > 0 else "B")
    assert followed == {"paper": ["A", "B", "A", "B"], "hyst": ["A", "A", "A", "A"]}
    assert hyst.postprocess(*far).qd[1] < 0  # B is now far better: switched
    hyst.reset()
    assert hyst.postprocess(*f2).qd[1] < 0  # reset forgets the target
    with pytest.raises(ValueError, match="switch_ratio"):
        ControlConfig(switch_ratio=-1)


def test_confidence_rank_against_the_quotient_and_its_sign_rule():
    V, ioc = np.array([0.2, 0.05, 0.0, -0.004]), np.array([0.9, 0.75, 0.6, 0.8])
    assert np.array_equal(confidence_rank(V, ioc, 0.0), V)
    r = confidence_rank(V, ioc, 2.0)
    np.testing.assert_allclose(r[:3], V[:3] / ioc[:3] ** 2)  # V >= 0: the quotient
    # V < 0: raised by the same amount a positive V of that size is, so less confidence never ranks lower
    np.testing.assert_allclose(r[3] - V[3], confidence_rank(-V[3:], ioc[3:], 2.0)[0] - (-V[3]))
    assert r[3] > V[3]
    assert np.all(confidence_rank(V, np.ones(4), 3.0) == V)  # certain clusters keep their V


def test_ioc_power_chooses_the_confident_cluster_over_the_nearer_one():
    """Two clusters: A nearer (V 0.08) at IoC 0.8, B farther (V 0.10) at IoC 0.95. The paper's min-V rule
    follows A; with ioc_power 2 (0.08 / 0.64 = 0.125 > 0.10 / 0.9025 = 0.111) the policy follows B, and
    the hysteresis keeps it on B while the ranks stay apart."""
    A, B = [(0, 0), (0, 1), (1, 0)], [(3, 3), (3, 2), (2, 3)]
    ioc, V, u = grid_with_targets([(A, 0.08, U_A), (B, 0.10, U_B)])
    ioc[0, 0], ioc[0, 1], ioc[1, 0] = 0.8, 0.75, 0.85
    for r, c in B:
        ioc[r, c] = 0.95
    paper = select_target(ioc, V, u, 0.6)
    sure = select_target(ioc, V, u, 0.6, ioc_power=2.0)
    a = paper.chosen
    assert np.allclose(paper.cluster_u[a], U_A) and np.allclose(sure.cluster_u[sure.chosen], U_B)
    np.testing.assert_allclose(sure.cluster_ioc[a], 0.8)  # mean IoC of A's three cells
    np.testing.assert_allclose(sure.cluster_ioc[1 - a], 0.95)
    np.testing.assert_allclose(sure.rank, sure.cluster_V / sure.cluster_ioc ** 2)
    np.testing.assert_array_equal(paper.rank, paper.cluster_V)
    base = dict(eta=0.0, gain=1.0, qdd_max=np.full(6, 1000.0))
    for power, sign in ((0.0, "A"), (2.0, "B")):
        pol = Policy(make_meta(grid=GRID), control=ControlConfig(**base, ioc_power=power))
        followed = ["A" if pol.postprocess(ioc, V, u).qd[0] > 0 else "B" for _ in range(3)]
        assert followed == [sign] * 3
        assert pol.postprocess(ioc, V, u).clf == pytest.approx(0.08 if sign == "A" else 0.10)  # V, not rank
    with pytest.raises(ValueError, match="ioc_power"):
        ControlConfig(ioc_power=-1)


def test_postprocess_momentum_and_statuses():
    ctl = ControlConfig(eta=0.6, gain=1.0, v_converged=0.05, k_converged=2, qdd_max=np.full(6, 1000.0))
    pol = Policy(make_meta(grid=GRID), control=ctl)
    ioc, V, u = grid_with_targets(TWO)
    c1 = pol.postprocess(ioc, V, u)
    assert c1.status == "tracking" and np.allclose(c1.qd, 0.4 * U_B) and np.isclose(c1.clf, 0.1)
    c2 = pol.postprocess(ioc, V, u)
    assert np.allclose(c2.qd, 0.6 * 0.4 * U_B + 0.4 * U_B)
    pol.reset()
    assert np.allclose(pol.postprocess(ioc, V, u).qd, 0.4 * U_B)
    # no target: decays to zero
    empty = (np.zeros((GRID, GRID)), V, u)
    last = pol.postprocess(*empty)
    assert last.status == "no_target" and last.clf is None and np.max(np.abs(last.qd)) < 0.4 * 0.5
    for _ in range(40):
        last = pol.postprocess(*empty)
    assert np.all(last.qd == 0)
    # converged after k frames below v_converged
    low = grid_with_targets([([(1, 1)], 0.01, U_A)])
    assert pol.postprocess(*low).status == "tracking"
    c = pol.postprocess(*low)
    assert c.status == "converged" and np.all(c.qd == 0)
    # non-finite output -> stopped
    bad = grid_with_targets([([(1, 1)], np.nan, U_A)])
    assert pol.postprocess(*bad).status == "stopped"


def test_settled_arm_converges_only_when_enabled():
    """V between v_converged and v_settle with a command below qd_settle: converged after k_settle
    frames when the rule is on, tracking forever when it is off, and never while the command is fast."""
    slow_u = np.full(6, 0.004)  # rad/s
    low = grid_with_targets([([(1, 1)], 0.003, slow_u)])
    fast = grid_with_targets([([(1, 1)], 0.003, np.full(6, 0.5))])
    base = dict(eta=0.0, gain=1.0, v_converged=1e-4, k_converged=2, qdd_max=np.full(6, 1000.0))
    off = Policy(make_meta(grid=GRID), control=ControlConfig(**base))
    assert all(off.postprocess(*low).status == "tracking" for _ in range(50))
    settle = dict(v_settle=0.005, qd_settle=0.01, k_settle=3)
    on = Policy(make_meta(grid=GRID), control=ControlConfig(**base, **settle))
    assert [on.postprocess(*low).status for _ in range(3)] == ["tracking", "tracking", "converged"]
    on.reset()
    assert all(on.postprocess(*fast).status == "tracking" for _ in range(20))
    high = grid_with_targets([([(1, 1)], 0.006, slow_u)])  # V above v_settle
    on.reset()
    assert all(on.postprocess(*high).status == "tracking" for _ in range(20))
    with pytest.raises(ValueError, match="qd_settle"):
        ControlConfig(qd_settle=0.0)


def test_dwell_converges_through_blips_that_restart_the_settled_count():
    """Near the goal a command that blips above qd_settle every few frames restarts the settled-arm
    count; the dwell rule's window means ignore the blips. It never fires on a fast or a high-V reach,
    and forgets its window when the target is lost."""
    quiet = grid_with_targets([([(1, 1)], 0.0005, np.full(6, 0.005))])
    blip = grid_with_targets([([(1, 1)], 0.0005, np.full(6, 0.03))])
    frames = ([quiet] * 4 + [blip]) * 20  # mean max|qd| 0.01 rad/s
    base = dict(eta=0.0, gain=1.0, qdd_max=np.full(6, 1000.0), v_settle=1e-3, qd_settle=0.01, k_settle=5)
    off = Policy(make_meta(grid=GRID), control=ControlConfig(**base, k_dwell=0))
    assert all(off.postprocess(*f).status == "tracking" for f in frames)
    on = Policy(make_meta(grid=GRID), control=ControlConfig(**base, k_dwell=20, qd_dwell=0.02))
    statuses = [on.postprocess(*f).status for f in frames[:20]]
    assert statuses == ["tracking"] * 19 + ["converged"]
    on.reset()
    fast = grid_with_targets([([(1, 1)], 0.0005, np.full(6, 0.05))])
    assert all(on.postprocess(*fast).status == "tracking" for _ in range(60))
    on.reset()
    high = grid_with_targets([([(1, 1)], 0.004, np.full(6, 0.005))])  # V above v_settle
    assert all(on.postprocess(*high).status == "tracking" for _ in range(60))
    on.reset()
    for f in frames[:15]:
        on.postprocess(*f)
    on.postprocess(np.zeros((GRID, GRID)), *quiet[1:])  # target lost: the window restarts
    assert all(on.postprocess(*f).status == "tracking" for f in frames[:19])
    for bad in (dict(k_dwell=-1), dict(k_dwell=2.5), dict(qd_dwell=0.0)):
        with pytest.raises(ValueError, match="dwell"):
            ControlConfig(**bad)


def test_step_on_onnx_graph(const_model):
    ioc, V, u = grid_with_targets(TWO)
    pol = Policy.load(const_model(ioc, V, u), threads=1)
    c = pol.step(FRAME, Q)
    assert c.status == "tracking" and c.n_cells == 6 and c.clusters == 2 and np.isclose(c.clf, 0.1)
    assert set(c.timings) >= {"preprocess", "inference", "postprocess", "control", "recovery", "total"}
    full = np.random.default_rng(1).integers(0, 256, (768, 1280, 3), dtype=np.uint8)
    assert pol.step(full, Q).status == "tracking"  # full-size frame


@pytest.mark.parametrize(
    "image,q",
    [
        (FRAME, np.array([0, 0, np.nan, 0, 0, 0])),
        (FRAME, np.zeros(5)),
        (FRAME, "abc"),
        (FRAME.astype(np.float32), Q),
        (FRAME[:, :, 0], Q),
        (np.zeros((100, 100, 3), np.uint8), Q),
        (None, Q),
    ],
)
def test_bad_inputs_stop(const_model, image, q):
    ioc, V, u = grid_with_targets(TWO)
    pol = Policy.load(const_model(ioc, V, u), threads=1)
    pol.step(FRAME, Q)
    c = pol.step(image, q)
    assert c.status == "stopped" and np.all(c.qd == 0) and c.reason
    assert pol.step(FRAME, Q).status == "tracking"  # recovers on the next good frame


def test_metadata_round_trip(const_model):
    meta = make_meta(lambda_diff=0.25, T_flange_tcp=np.diag([1.0, -1.0, -1.0, 1.0]))
    assert ModelMeta.from_props(meta.to_props()).to_props() == meta.to_props()
    ioc, V, u = grid_with_targets(TWO)
    pol = Policy.load(const_model(ioc, V, u, meta=meta), threads=1)
    assert pol.meta.to_props() == meta.to_props()
    assert np.allclose(pol.T_flange_tcp, np.diag([1.0, -1.0, -1.0, 1.0]))


def test_load_errors(tmp_path, const_model):
    with pytest.raises(PolicyLoadError, match="does not exist"):
        Policy.load(tmp_path / "none.onnx")
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    with pytest.raises(PolicyLoadError, match="cannot load"):
        Policy.load(tmp_path / "bad.onnx")
    ioc, V, u = grid_with_targets(TWO)
    props = make_meta().to_props()
    props.pop("lyrn.grid")
    with pytest.raises(PolicyLoadError, match="lyrn.grid"):
        Policy.load(const_model(ioc, V, u, props=props))
    props = make_meta().to_props()
    props["lyrn.crop"] = "[1, 2"
    with pytest.raises(PolicyLoadError, match="lyrn.crop"):
        Policy.load(const_model(ioc, V, u, props=props, name="c.onnx"))
    assert len(REQUIRED_KEYS) == 15


def test_control_from_value_gradient_recovers_clf_control():
    """eq. 5 solved for u from finite differences of the exact V gives eq. 2's u."""
    from lyrn_runtime import kinematics as kin
    from lyrn_runtime.lyapunov import ClfConfig, clf_control, clf_value_at, control_from_value_gradient
    from lyrn_runtime.objects import mug_goal

    T = np.eye(4)
    T[:3, 3] = [0.05, -0.5, 0.0]
    G = mug_goal(T)
    q = kin.Q_HOME + np.array([0.2, -0.1, 0.15, 0.1, -0.2, 0.3])
    _, u = clf_control(q, G, cfg=ClfConfig(u_max=1e9))
    h = 1e-6
    g = np.array([(clf_value_at(q + h * e, G) - clf_value_at(q - h * e, G)) / (2 * h) for e in np.eye(6)])
    np.testing.assert_allclose(control_from_value_gradient(q, g, damping=1e-12), u, rtol=1e-4, atol=1e-6)


def test_gradient_u_source_uses_the_chosen_cluster_value_slope():
    from lyrn_runtime.lyapunov import jtqj

    ctl = ControlConfig(eta=0.0, gain=1.0, qdd_max=np.full(6, 1000.0), qd_max=np.full(6, 3.0))
    pol = Policy(make_meta(grid=GRID), control=ctl, u_source="gradient", grad_step=0.01)
    ioc, V, u = grid_with_targets(TWO)
    slope = np.array([0.01, -0.02, 0.0, 0.005, 0.0, 0.0])  # dV/dq of the chosen (V = 0.1) cluster
    V_pert = np.repeat(V[None], 6, axis=0) + 0.01 * slope[:, None, None]
    q = np.array([1.5, -1.5, 1.5, -1.5, -1.5, 0.0])
    cmd = pol.postprocess(ioc, V, u, V_perturbed=V_pert, q=q)
    expected = -np.linalg.solve(jtqj(q, pol.T_flange_tcp) + 1e-4 * np.eye(6), slope)  # the model's tcp
    np.testing.assert_allclose(cmd.u_hat, expected, rtol=1e-6, atol=1e-9)
    blend = Policy(make_meta(grid=GRID), control=ctl, u_source="blend", grad_step=0.01)
    cmd_b = blend.postprocess(ioc, V, u, V_perturbed=V_pert, q=q)
    np.testing.assert_allclose(cmd_b.u_hat, 0.5 * (expected + U_B), rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError, match="u_source"):
        Policy(make_meta(grid=GRID), u_source="magic")


def test_paper_rule_is_off_by_default_and_on_for_the_oracle():
    """v_converged = 0 (the network default) never converges on a low or negative V while the arm moves;
    v_converged > 0 (the oracle's setting) does; both tests off is refused."""
    from lyrn_runtime.run import ORACLE_CONTROL

    negative = grid_with_targets([([(1, 1)], -0.01, np.full(6, 0.5))])
    fast = dict(eta=0.0, gain=1.0, qdd_max=np.full(6, 1000.0))
    default = Policy(make_meta(grid=GRID), control=ControlConfig(**fast))
    assert ControlConfig().v_converged == 0.0
    assert all(default.postprocess(*negative).status == "tracking" for _ in range(30))
    paper = Policy(make_meta(grid=GRID), control=ControlConfig(**fast, v_converged=1e-4, k_converged=3))
    assert [paper.postprocess(*negative).status for _ in range(3)] == ["tracking", "tracking", "converged"]
    assert ControlConfig(**ORACLE_CONTROL).v_converged > 0
    with pytest.raises(ValueError, match="no convergence test"):
        ControlConfig(v_converged=0.0, v_settle=0.0)


def _guarded(pol, ioc, V, u, q, dt=None):
    """What ``Policy.step`` does after inference: postprocess, then the blocked-motion guard."""
    qd_sent = pol._state.qd_prev.copy()
    dt = pol.control.dt if dt is None else dt
    return pol._stall_guard(pol.postprocess(ioc, V, u, dt=dt), q, qd_sent, dt)


def test_blocked_motion_recovery_lifts_hovers_then_resumes():
    """An arm that does not follow its commands for stall_frames frames is lifted straight up (base +z,
    no rotation) for lift_frames frames, then tracks with no descent for hover_frames frames, then the
    network's command resumes; an arm that follows, or the default (off), is left alone."""
    from lyrn_runtime.control import lift_command, no_descent
    from lyrn_runtime.kinematics import fk_and_body_jacobian
    from lyrn_runtime.policy import LIFTING, NO_DESCENT, recovery_phase

    cells = [(0, 0), (0, 1), (1, 0)]
    ioc, V, u = grid_with_targets([(cells, 0.05, U_A)])
    cfg = ControlConfig(eta=0.0, gain=1.0, qdd_max=np.full(6, 1000.0), stall_frames=3, stall_commanded=0.02,
                        lift_frames=2, hover_frames=2)
    pol = Policy(make_meta(grid=GRID), control=cfg)
    q = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0])
    out = [_guarded(pol, ioc, V, u, q) for _ in range(11)]
    kinds = [recovery_phase(c) for c in out]
    assert kinds == [None] * 3 + [LIFTING] * 2 + [NO_DESCENT] * 2 + [None] * 3 + [LIFTING]
    assert out[3].reason == "blocked-motion recovery: lifting (1 frames left)"
    lift = out[3].qd
    np.testing.assert_allclose(lift, lift_command(q, pol.T_flange_tcp, cfg.lift_speed, U_A, cfg), atol=1e-12)
    T, J = fk_and_body_jacobian(q, pol.T_flange_tcp)
    tw = J @ lift
    np.testing.assert_allclose(tw[:3], 0.0, atol=1e-9)
    np.testing.assert_allclose(T[:3, :3] @ tw[3:], [0.0, 0.0, cfg.lift_speed], atol=1e-9)
    np.testing.assert_allclose(out[5].qd, no_descent(U_A, q, pol.T_flange_tcp, out[4].qd, cfg), atol=1e-12)
    np.testing.assert_allclose(out[7].qd, U_A)  # resumed: the network's command again
    assert all(c.status == "tracking" for c in out)

    following = Policy(make_meta(grid=GRID), control=cfg)  # moves as commanded: never lifted
    qk = q.copy()
    for _ in range(12):
        cmd = _guarded(following, ioc, V, u, qk)
        assert recovery_phase(cmd) is None
        qk = qk + cmd.qd * cfg.dt

    # close above the goal (V_hat < hover_release) the hover ends at once
    ioc2, V2, u2 = grid_with_targets([(cells, 0.003, U_A)])
    near = Policy(make_meta(grid=GRID), control=cfg)
    kinds = [recovery_phase(_guarded(near, ioc2, V2, u2, q)) for _ in range(6)]
    assert kinds == [None] * 3 + [LIFTING] * 2 + [None]

    # the first lift frame respects the acceleration limit against the command sent the frame before
    limited = ControlConfig(eta=0.0, gain=1.0, stall_frames=3, stall_commanded=0.005)
    pol = Policy(make_meta(grid=GRID), control=limited)
    out = [_guarded(pol, ioc, V, u, q) for _ in range(5)]
    assert recovery_phase(out[3]) == LIFTING
    assert np.all(np.abs(out[3].qd - out[2].qd) <= limited.qdd_max * limited.dt + 1e-12)

    assert ControlConfig().stall_frames == 25 and ControlConfig().hover_frames == 0  # the defaults
    with pytest.raises(ValueError, match="stall_frames"):
        ControlConfig(stall_frames=-1)
    with pytest.raises(ValueError, match="hover_frames"):
        ControlConfig(hover_frames=-1)
    with pytest.raises(ValueError, match="stall_follow"):
        ControlConfig(stall_follow=1.5)


def test_momentum_precedence_explicit_config_over_model_metadata():
    """ControlConfig.eta None (the default) takes the model's lyrn.momentum_eta; an explicit eta wins."""
    from lyrn_runtime.control import MOMENTUM_ETA

    meta = make_meta(momentum_eta=0.3)
    assert Policy(meta).control.eta == 0.3
    assert Policy(meta, control=ControlConfig(gain=1.5)).control.eta == 0.3
    assert Policy(meta, control=ControlConfig(eta=0.8)).control.eta == 0.8
    assert ControlConfig().eta is None and MOMENTUM_ETA == 0.6
    with pytest.raises(ValueError, match="eta"):
        ControlConfig(eta=1.0)


def test_a_calibration_crop_that_is_not_the_models_is_an_error():
    from types import SimpleNamespace

    from lyrn_runtime.run import CropMismatchError, check_crop

    meta = make_meta()  # crop (256, 0, 768, 768) of 1280x768
    check_crop(meta, SimpleNamespace(crop=(256, 0, 768, 768), image_size=(1280, 768)))
    check_crop(meta, SimpleNamespace(crop=(128, 0, 384, 384), image_size=(640, 384)))  # same view, half scale
    with pytest.raises(CropMismatchError, match="not the model's crop"):
        check_crop(meta, SimpleNamespace(crop=(200, 0, 768, 768), image_size=(1280, 768)))
