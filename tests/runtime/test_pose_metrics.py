"""The pose baseline's accuracy measures (``lyrn_runtime.pose_metrics``): the mug's model points, ADD-S
against a brute-force double loop, its symmetry, the thresholds and the table-plane translation error."""

import numpy as np
import pytest

from lyrn_runtime.objects import MUG, MugGeometry
from lyrn_runtime.pose_metrics import (
    ADD_S_THRESHOLD,
    PAPER_THRESHOLD_M,
    TRANSLATION_THRESHOLD_M,
    add_s,
    add_s_correct,
    diameter_threshold_m,
    mug_model_points,
    translation_error_2d,
)


def _pose(rng=None, yaw=0.0, xyz=(0.0, 0.0, 0.0), rvec=None):
    """(4, 4): a turn ``yaw`` about z (or a random rotation with ``rng``) and the translation ``xyz``."""
    T = np.eye(4)
    if rng is not None:
        q = rng.normal(size=4)
        w, x, y, z = q / np.linalg.norm(q)
        T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    else:
        c, s = np.cos(yaw), np.sin(yaw)
        T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = xyz
    return T


def _brute_add_s(T_est, T_true, P):
    total = 0.0
    for p in P:
        a = T_true[:3, :3] @ p + T_true[:3, 3]
        total += min(np.linalg.norm(a - (T_est[:3, :3] @ q + T_est[:3, 3])) for q in P)
    return total / len(P)


def _rings(n_angles=24, n_z=5, r=MUG.outer_radius, h=MUG.height):
    """(n_angles * n_z, 3): a cylinder of rings of ``n_angles`` equally spaced points: symmetric under
    turns about z by multiples of 2 pi / n_angles."""
    a = 2 * np.pi * np.arange(n_angles) / n_angles
    z = np.linspace(0.0, h, n_z)
    A, Z = np.meshgrid(a, z)
    return np.stack([r * np.cos(A), r * np.sin(A), Z], -1).reshape(-1, 3)


def test_model_points_lie_on_the_mug_and_cover_it():
    P = mug_model_points()
    assert 1800 <= len(P) <= 2200 and np.all(np.isfinite(P))
    ri, ro, h, b = MUG.inner_radius, MUG.outer_radius, MUG.height, MUG.bottom
    rho = np.hypot(P[:, 0], P[:, 1])
    handle = rho > ro + 1e-9  # the handle's faces start at the outer wall and stick out
    body = P[~handle]
    rb = np.hypot(body[:, 0], body[:, 1])
    on = {
        "outer wall": np.isclose(rb, ro),
        "inner wall": np.isclose(rb, ri) & (body[:, 2] >= b - 1e-12),
        "rim": np.isclose(body[:, 2], h) & (rb >= ri - 1e-12) & (rb <= ro + 1e-12),
        "bottom": np.isclose(body[:, 2], 0.0) & (rb <= ro + 1e-12),
        "cavity floor": np.isclose(body[:, 2], b) & (rb <= ri + 1e-12),
    }
    assert np.all(np.any(list(on.values()), axis=0)), "a body point off the mug's surface"
    area = {"outer wall": 2 * np.pi * ro * h, "inner wall": 2 * np.pi * ri * (h - b),
            "rim": np.pi * (ro**2 - ri**2), "bottom": np.pi * ro**2, "cavity floor": np.pi * ri**2}
    density = [on[k].sum() / area[k] for k in on]  # points per m^2, the same on each face
    assert max(density) / min(density) < 1.3, density
    hp = P[handle]
    assert len(hp) > 0.03 * len(P)
    assert hp[:, 0].max() == pytest.approx(ro + MUG.handle_reach, abs=1e-12)
    assert np.all(np.abs(hp[:, 1]) <= MUG.handle_width / 2 + 1e-12)
    assert hp[:, 2].min() >= MUG.handle_z[0] - 1e-12 and hp[:, 2].max() <= MUG.handle_z[1] + 1e-12
    assert not (np.abs(mug_model_points(handle=False)[:, 0]) > ro + 1e-12).any()


def test_model_points_are_deterministic_for_a_seed():
    np.testing.assert_array_equal(mug_model_points(seed=3), mug_model_points(seed=3))
    assert not np.array_equal(mug_model_points(seed=3), mug_model_points(seed=4))
    big = MugGeometry(inner_radius=0.05, handle_reach=0.04)
    assert mug_model_points(big)[:, 0].max() == pytest.approx(big.outer_radius + 0.04)


def test_add_s_matches_a_brute_force_double_loop(rng):
    P = rng.uniform(-0.05, 0.05, (60, 3))
    for _ in range(5):
        T_est = _pose(rng, xyz=rng.uniform(-0.5, 0.5, 3))
        T_true = _pose(rng, xyz=rng.uniform(-0.5, 0.5, 3))
        assert add_s(T_est, T_true, P, chunk=7) == pytest.approx(_brute_add_s(T_est, T_true, P), rel=1e-12)
    T_true = _pose(rng, xyz=(0.1, -0.5, 0.0))
    T_est = T_true.copy()
    T_est[:3, 3] += [0.004, -0.002, 0.001]  # near: most nearest points are the points themselves
    assert add_s(T_est, T_true, P) == pytest.approx(_brute_add_s(T_est, T_true, P), rel=1e-12)


def test_add_s_is_zero_for_the_same_pose_and_for_a_symmetric_turn(rng):
    T = _pose(rng, xyz=(0.1, -0.5, 0.0))
    assert add_s(T, T, mug_model_points()) < 1e-15
    rings = _rings()
    step = np.eye(4)
    step[:3, :3] = _pose(yaw=2 * np.pi * 5 / 24)[:3, :3]  # 5 of the rings' 24 angular steps
    assert add_s(T @ step, T, rings) < 1e-12
    assert add_s(T @ _pose(yaw=np.pi / 24), T, rings) > 0.003  # half a step off: the rings' spacing
    # sampled, the body's surface is only near-symmetric: the floor is the sampling's (about 1.5 mm)
    body = mug_model_points(handle=False)
    floor = max(add_s(T @ _pose(yaw=a), T, body) for a in (0.1, 1.0, np.pi))
    assert 0.0 < floor < 0.0025


def test_add_s_sees_the_handle_turned(rng):
    T = _pose(yaw=0.4, xyz=(0.05, -0.5, 0.0))
    P, body = mug_model_points(), mug_model_points(handle=False)
    turned, body_turned = add_s(T @ _pose(yaw=np.pi), T, P), add_s(T @ _pose(yaw=np.pi), T, body)
    assert turned > body_turned + 0.001  # the handle's points have no partner on the far side
    assert turned < PAPER_THRESHOLD_M  # ADD-S forgives it all the same: 6 % of the surface
    assert add_s(T @ _pose(yaw=0.05), T, P) < turned  # a small turn moves the handle less


def test_add_s_grows_with_translation_and_is_at_most_its_length():
    P = mug_model_points(n=800)
    steps = (0.0, 0.005, 0.02, 0.05)
    for axis in (0, 2):  # across the axis and along it (where the walls slide onto themselves)
        errs = [add_s(_pose(xyz=np.eye(3)[axis] * d), np.eye(4), P) for d in steps]
        assert np.all(np.diff(errs) > 0) and np.all(np.array(errs) <= np.array(steps) + 1e-12)
    far = add_s(_pose(xyz=(0.5, 0.0, 0.0)), np.eye(4), P)  # far off, every point is about 0.5 m away
    assert 0.5 - np.ptp(P[:, 0]) < far <= 0.5


def test_thresholds():
    assert ADD_S_THRESHOLD == 0.1 and PAPER_THRESHOLD_M == 0.012 and TRANSLATION_THRESHOLD_M == 0.03
    assert diameter_threshold_m() == pytest.approx(0.0092)
    assert diameter_threshold_m(MugGeometry(inner_radius=0.05, wall=0.01)) == pytest.approx(0.012)
    P = mug_model_points(n=800)
    near, far = _pose(xyz=(0.005, 0.0, 0.0)), _pose(xyz=(0.03, 0.0, 0.0))
    assert add_s_correct(near, np.eye(4), P) and not add_s_correct(far, np.eye(4), P)
    e = add_s(near, np.eye(4), P)
    assert add_s_correct(near, np.eye(4), P, threshold_m=e + 1e-9)
    assert not add_s_correct(near, np.eye(4), P, threshold_m=e)  # strictly below
    assert isinstance(add_s_correct(near, np.eye(4), P), bool)


def test_translation_error_2d_by_hand(rng):
    a = _pose(rng, xyz=(0.10, -0.50, 0.00))
    b = _pose(rng, xyz=(0.13, -0.46, 0.70))  # z and the rotation do not count
    assert translation_error_2d(a, b) == pytest.approx(0.05)
    assert translation_error_2d(b, a) == pytest.approx(0.05)
    assert translation_error_2d(a, a) == 0.0
