"""Near-miss rollouts (``DatagenConfig.near_miss``): the goal beside the mug, the labels the real mugs'."""

from dataclasses import replace

import numpy as np
import pytest

from lyrn_train.near_miss import NearMissConfig, draw_goal, near_miss_rng, offset_goal


def _goal():
    T = np.eye(4)
    c, s = np.cos(0.7), np.sin(0.7)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]] @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.05, -0.5, 0.07]
    return T


def test_offset_goal_moves_the_position_only():
    T = _goal()
    O = offset_goal(T, 0.1, np.pi / 2, 0.03)
    np.testing.assert_array_equal(O[:3, :3], T[:3, :3])
    np.testing.assert_allclose(O[:3, 3], T[:3, 3] + [0.0, 0.1, 0.03], atol=1e-15)
    assert T[1, 3] == -0.5  # the input is not modified


def test_draws_stay_in_their_ranges_at_their_rate_and_are_seeded():
    cfg = NearMissConfig(prob=0.3, lateral=(0.05, 0.12), lift=(0.0, 0.08))
    T = _goal()
    offsets = [draw_goal(T, cfg, near_miss_rng(11, i, 0))[1] for i in range(2000)]
    hits = np.array([o for o in offsets if o is not None])
    assert abs(len(hits) / 2000 - 0.3) < 0.04
    lateral = np.hypot(hits[:, 0], hits[:, 1])
    assert lateral.min() >= 0.05 - 1e-12 and lateral.max() <= 0.12 + 1e-12
    assert hits[:, 2].min() >= 0.0 and hits[:, 2].max() <= 0.08
    angles = np.arctan2(hits[:, 1], hits[:, 0])
    assert np.histogram(angles, bins=4, range=(-np.pi, np.pi))[0].min() > 0.15 * len(hits)  # every side
    a, b = (draw_goal(T, cfg, near_miss_rng(11, 5, 2)) for _ in range(2))
    np.testing.assert_array_equal(a[0], b[0])
    goal, offset = draw_goal(T, NearMissConfig(), near_miss_rng(11, 0, 0))
    assert goal is T and offset is None


@pytest.mark.parametrize("kw", [{"prob": 1.5}, {"lateral": (0.1, 0.05)}, {"lift": (-0.01, 0.02)}])
def test_bad_configs_are_refused(kw):
    with pytest.raises(ValueError, match="NearMissConfig"):
        NearMissConfig(**kw)


def test_near_miss_samples_put_the_tcp_beside_the_mug_with_the_real_mugs_labels(tmp_path):
    pytest.importorskip("pybullet")
    from _datagen_variants import BASE, _generate

    from lyrn_runtime.kinematics import T_FLANGE_TCP, forward_kinematics
    from lyrn_runtime.lyapunov import clf_control

    assert replace(BASE, near_miss=NearMissConfig()).digest() == BASE.digest()  # off: the same dataset
    cfg = replace(BASE, scenes=10, samples_per_scene=3, near_miss=NearMissConfig(prob=1.0))
    m, a = _generate(cfg, tmp_path)
    assert m["config"]["near_miss"]["prob"] == 1.0 and m["config_digest"] != BASE.digest()
    offset = a["near_miss"]  # (N, 3) m
    assert np.isfinite(offset).all()
    near, n = 0, len(a["q"])
    for i in range(n):
        q, k = a["q"][i].astype(float), int(a["followed"][i])
        goal = a["T_base_goal"][i, k].astype(float)
        V, u = clf_control(q, goal)  # labels: the real mug, not the goal the rollout headed for
        assert a["V"][i, k] == pytest.approx(V, rel=1e-4, abs=1e-7)
        np.testing.assert_allclose(a["u"][i, k], u, rtol=1e-4, atol=1e-6)
        tcp = forward_kinematics(q, T_FLANGE_TCP)[:3, 3]
        if np.linalg.norm(tcp - (goal[:3, 3] + offset[i])) < 0.02:  # reached the goal beside the mug
            near += 1
            assert np.hypot(*(tcp - goal[:3, 3])[:2]) > 0.03 and V > 1e-3
    assert near >= 0.25 * n
