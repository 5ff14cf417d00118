import numpy as np
import pytest

pytest.importorskip("pybullet")


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_marker_projects_to_K_R_t(scene, scale):
    """A small bright sphere at a known base point lands within 1 px of K [R|t] X."""
    p, c = scene.p, scene.client
    scene.reset(0, n_mugs=1, n_clutter=0)
    scene.camera.T_base_cam = None  # no jitter: the calibration pose
    cal = scene.calib
    X = np.array([0.05, -0.45, 0.02])
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.004, rgbaColor=[1, 0, 1, 1], physicsClientId=c)
    body = p.createMultiBody(0, -1, vis, basePosition=X.tolist(), physicsClientId=c)
    scene.set_q(np.array([0.0, -2.5, 1.0, -1.0, -1.0, 0.0]))  # arm out of the way
    try:
        a = scene.render(scale).astype(int)
        p.changeVisualShape(body, -1, rgbaColor=[0, 0, 0, 0], physicsClientId=c)
        b = scene.render(scale).astype(int)
    finally:
        p.removeBody(body, physicsClientId=c)
    diff = np.abs(a - b).sum(axis=2) > 30
    vs, us = np.nonzero(diff)
    assert len(us) > 3
    H, W = a.shape[:2]
    uv = cal.project(X[None])[0]
    sx, sy = W / cal.image_size[0], H / cal.image_size[1]
    expected = ((uv[0] + 0.5) * sx - 0.5, (uv[1] + 0.5) * sy - 0.5)
    assert abs(us.mean() - expected[0]) < 1.0 and abs(vs.mean() - expected[1]) < 1.0


def test_read_is_50hz_of_sim_time(scene):
    scene.reset(1)
    scene.camera.scale = 0.1
    f0, t0 = scene.camera.read()
    f1, t1 = scene.camera.read()
    assert t0 == t1 and f0 is f1
    scene.step(int(round(0.02 / scene.config.time_step)))
    _, t2 = scene.camera.read()
    assert np.isclose(t2 - t0, 0.02)
    scene.camera.scale = 1.0
