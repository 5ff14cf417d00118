import numpy as np
import pytest

from lyrn_runtime import kinematics as kin
from lyrn_runtime import lyapunov as ly
from lyrn_runtime.objects import MUG, mug_goal
from lyrn_runtime.se3 import exp_se3, hat, rotvec_to_matrix

TCP = kin.T_FLANGE_TCP


def _random_pose(rng, pos_scale=0.3):
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(rng.normal(size=3))
    T[:3, 3] = rng.normal(size=3) * pos_scale
    return T


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _random_mug_pose(rng):
    T = np.eye(4)
    T[:3, :3] = _rz(rng.uniform(-np.pi, np.pi))
    T[:3, 3] = [rng.uniform(-0.16, 0.16), rng.uniform(-0.62, -0.38), 0.0]
    return T


def test_symmetric_goal_matches_brute_force(rng):
    for _ in range(100):
        T_H, T_G = _random_pose(rng), _random_pose(rng)
        star = ly.symmetric_goal(T_H, T_G, ly.MUG_SYMMETRY)
        angles = np.linspace(-np.pi, np.pi, 20001)
        costs = [np.sum((T_H[:3, :3] - T_G[:3, :3] @ _rz(a)) ** 2) for a in angles]
        brute = np.min(costs)
        assert np.sum((T_H[:3, :3] - star[:3, :3]) ** 2) <= brute + 1e-7
        np.testing.assert_allclose(star[:3, 3], T_G[:3, 3])
        # the goal's z axis (symmetry axis) is kept
        np.testing.assert_allclose(star[:3, 2], T_G[:3, 2], atol=1e-12)


def test_symmetric_goal_discrete_flip(rng):
    flip = np.diag([1.0, -1.0, -1.0])
    sym = ly.Symmetry(continuous_z=False, discrete=(flip,))
    for _ in range(50):
        T_H, T_G = _random_pose(rng), _random_pose(rng)
        star = ly.symmetric_goal(T_H, T_G, sym)
        c0 = np.sum((T_H[:3, :3] - T_G[:3, :3]) ** 2)
        c1 = np.sum((T_H[:3, :3] - T_G[:3, :3] @ flip) ** 2)
        assert np.isclose(np.sum((T_H[:3, :3] - star[:3, :3]) ** 2), min(c0, c1))


def test_clf_value_is_half_squared_frobenius(rng):
    A, B = _random_pose(rng), _random_pose(rng)
    assert np.isclose(ly.clf_value(A, B), 0.5 * np.linalg.norm(A - B, "fro") ** 2)


def test_gradient_against_finite_differences_along_body_twists(rng):
    for _ in range(50):
        T_H, T_G = _random_pose(rng), _random_pose(rng)
        G = ly.clf_gradient(T_H, T_G)
        for _ in range(5):
            xi = rng.normal(size=6)
            h = 1e-6
            fd = (ly.clf_value(T_H @ exp_se3(h * xi), T_G) - ly.clf_value(T_H @ exp_se3(-h * xi), T_G)) / (
                2 * h
            )
            assert np.isclose(np.sum(G * hat(xi)), fd, atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("w", [(1.0, 1.0), (2.0, 0.5)])
def test_weighted_gradient_against_finite_differences(rng, w):
    for _ in range(30):
        T_H, T_G = _random_pose(rng), _random_pose(rng)
        G = ly.clf_gradient(T_H, T_G, *w)
        for _ in range(5):
            xi = rng.normal(size=6)
            h = 1e-6
            fd = (
                ly.clf_value(T_H @ exp_se3(h * xi), T_G, *w) - ly.clf_value(T_H @ exp_se3(-h * xi), T_G, *w)
            ) / (2 * h)
            assert np.isclose(np.sum(G * hat(xi)), fd, atol=1e-7, rtol=1e-6)


def test_weighted_value_reduces_to_paper():
    rng = np.random.default_rng(3)
    A, B = _random_pose(rng), _random_pose(rng)
    assert np.isclose(ly.clf_value(A, B, 1.0, 1.0), 0.5 * np.linalg.norm(A - B, "fro") ** 2)


def test_position_error_decays_per_axis_in_goal_frame(rng):
    """With u = -J^-1 grad V, de/dt = -W e for the tcp position e in the goal frame."""
    cfg = ly.ClfConfig(u_max=1e9)
    q = kin.Q_HOME + rng.uniform(-0.3, 0.3, 6)
    T_goal = mug_goal(_random_mug_pose(rng))
    _, u = ly.clf_control(q, T_goal, cfg=cfg)
    h = 1e-6

    def e_of(qq):
        T_H = kin.forward_kinematics(qq, TCP)
        G = ly.symmetric_goal(T_H, T_goal)
        return G[:3, :3].T @ (T_H[:3, 3] - G[:3, 3])

    de = (e_of(q + h * u) - e_of(q - h * u)) / (2 * h)
    np.testing.assert_allclose(
        de, -np.array([cfg.w_lateral, cfg.w_lateral, cfg.w_axial]) * e_of(q), atol=1e-6
    )


def test_dv_dt_equals_minus_grad_norm_and_is_negative(rng):
    checked = 0
    while checked < 100:
        q = kin.Q_HOME + rng.uniform(-0.6, 0.6, 6)
        if np.linalg.svd(kin.body_jacobian(q, TCP), compute_uv=False)[-1] < ly.DEFAULT_CLF.sigma_threshold:
            continue
        T_goal = mug_goal(_random_mug_pose(rng))
        V, u = ly.clf_control(q, T_goal, cfg=ly.ClfConfig(u_max=1e9))
        h = 1e-6
        dV = (ly.clf_value_at(q + h * u, T_goal) - ly.clf_value_at(q - h * u, T_goal)) / (2 * h)
        T_H = kin.forward_kinematics(q, TCP)
        cfg = ly.DEFAULT_CLF
        G = ly.clf_gradient(T_H, ly.symmetric_goal(T_H, T_goal), cfg.w_lateral, cfg.w_axial)
        assert np.isclose(dV, -np.sum(G * G), rtol=1e-5, atol=1e-9)
        assert dV < 0
        checked += 1


def test_differential_residual_vanishes_with_d(rng):
    q = kin.Q_HOME + rng.uniform(-0.4, 0.4, 6)
    T_goal = mug_goal(_random_mug_pose(rng))
    V, u = ly.clf_control(q, T_goal, cfg=ly.ClfConfig(u_max=1e9))
    M = ly.jtqj(q)
    prev = np.inf
    for d in (1e-1, 1e-2, 1e-3, 1e-4):
        Vp = np.array([ly.clf_value_at(q + d * np.eye(6)[i], T_goal) for i in range(6)])
        r = np.abs(ly.differential_residual(M, u, V, Vp, np.full(6, d))).max()
        assert r < prev
        prev = r
    assert prev < 1e-3


def test_singularity_gives_bounded_finite_control():
    q = kin.Q_HOME.copy()
    q[4] = 0.0  # wrist singularity: joints 4 and 6 aligned
    assert np.linalg.svd(kin.body_jacobian(q, TCP), compute_uv=False)[-1] < 1e-9
    T_goal = mug_goal(
        np.eye(4) @ np.diag([1, 1, 1, 1.0]) + np.array([[0, 0, 0, 0.1], [0, 0, 0, -0.5], [0] * 4, [0] * 4])
    )
    V, u = ly.clf_control(q, T_goal)
    assert np.all(np.isfinite(u)) and np.abs(u).max() <= ly.DEFAULT_CLF.u_max + 1e-12
    # still a descent direction
    h = 1e-6
    assert ly.clf_value_at(q + h * u, T_goal) < V


def test_mug_goal_frame_convention():
    T_mug = np.eye(4)
    T_mug[:3, 3] = [0.1, -0.5, 0.0]
    G = mug_goal(T_mug)
    np.testing.assert_allclose(G[:3, 2], [0, 0, -1])  # z into the cavity
    np.testing.assert_allclose(G[:3, 3], [0.1, -0.5, MUG.height - MUG.grasp_depth])


def _reachable_start(rng):
    while True:
        T = np.eye(4)
        T[:3, :3] = rotvec_to_matrix(rng.uniform(-0.5, 0.5, 3)) @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = [rng.uniform(-0.25, 0.25), rng.uniform(-0.7, -0.3), rng.uniform(0.15, 0.45)]
        res = kin.inverse_kinematics(T, tcp=TCP, rng=rng, cfg=kin.IKConfig(n_random_seeds=3))
        if res.success:
            return res.q


@pytest.mark.slow
def test_closed_loop_rollouts_converge_monotonically(rng):
    steps_needed = []
    dt = 0.05  # s, kinematic Euler step with unit gain
    for _ in range(200):
        q = _reachable_start(rng)
        T_goal = mug_goal(_random_mug_pose(rng))
        V_prev, _ = ly.clf_control(q, T_goal)
        for step in range(1, 2001):
            V, u = ly.clf_control(q, T_goal)
            assert V <= V_prev + 1e-12
            V_prev = V
            if V < 1e-6:
                steps_needed.append(step)
                break
            q = q + dt * u
        else:
            pytest.fail(f"no convergence, V={V}")
    print(f"steps to V<1e-6: median {np.median(steps_needed)}, max {np.max(steps_needed)}")
    assert np.max(steps_needed) < 2000
