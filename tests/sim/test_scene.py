import numpy as np
import pytest

pytest.importorskip("pybullet")

from lyrn_runtime.kinematics import Q_HOME, forward_kinematics  # noqa: E402
from lyrn_runtime.objects import MUG  # noqa: E402
from lyrn_runtime.sim.util import pq_to_pose  # noqa: E402


def test_flange_pose_matches_forward_kinematics(scene):
    rng = np.random.default_rng(0)
    p = scene.p
    for _ in range(100):
        q = rng.uniform(-np.pi, np.pi, 6)
        scene.set_q(q)
        st = p.getLinkState(
            scene.robot_id, scene.flange_link, computeForwardKinematics=True, physicsClientId=scene.client
        )
        T_pb, T_fk = pq_to_pose(st[4], st[5]), forward_kinematics(q)
        assert np.linalg.norm(T_pb[:3, 3] - T_fk[:3, 3]) < 1e-6
        R_err = T_pb[:3, :3].T @ T_fk[:3, :3]
        assert (
            np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)) < 1e-6
            or np.abs(R_err - np.eye(3)).max() < 1e-7
        )
        np.testing.assert_allclose(scene.get_q(), q, atol=1e-12)


def test_reset_is_deterministic_and_mugs_do_not_overlap(scene):
    scene.reset(11)
    poses, img = scene.mug_poses(), scene.render(1 / 8)
    clutter = [
        scene.p.getBasePositionAndOrientation(c.body, physicsClientId=scene.client)
        for c in scene.active_clutter
    ]
    scene.reset(12)
    scene.reset(11)
    assert all(np.allclose(a, b) for a, b in zip(poses, scene.mug_poses(), strict=True))
    assert clutter == [
        scene.p.getBasePositionAndOrientation(c.body, physicsClientId=scene.client)
        for c in scene.active_clutter
    ]
    np.testing.assert_array_equal(img, scene.render(1 / 8))
    for seed in range(30):
        scene.reset(seed)
        P = [T[:2, 3] for T in scene.mug_poses()]
        assert 1 <= len(P) <= 4 and len(scene.active_clutter) <= 6
        for i, a in enumerate(P):
            assert -0.16 <= a[0] <= 0.16 and -0.62 <= a[1] <= -0.38
            assert all(np.linalg.norm(a - b) >= 2 * MUG.outer_radius for b in P[i + 1 :])
        assert not scene.in_collision()  # Q_HOME is clear


def test_mug_goals_and_counts(scene):
    scene.reset(3, n_mugs=4, n_clutter=6)
    assert len(scene.mug_goals()) == 4
    G, T = scene.mug_goals()[0], scene.mug_poses()[0]
    assert np.isclose(G[2, 3] - T[2, 3], MUG.height - MUG.grasp_depth)
    assert np.allclose(G[:3, 2], [0, 0, -1])
    with pytest.raises(ValueError, match="n_mugs"):
        scene.reset(0, n_mugs=5)


def test_in_collision_detects_table_and_mug(scene):
    scene.reset(5, n_mugs=1, n_clutter=0)
    scene.set_q(Q_HOME)
    assert not scene.in_collision()
    q = Q_HOME.copy()
    q[1] += 1.2  # shoulder down into the table
    scene.set_q(q)
    assert "table" in scene.collisions()
    from lyrn_runtime.kinematics import T_FLANGE_TCP, inverse_kinematics

    T = scene.mug_poses()[0].copy()
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] += MUG.height / 2  # fingertips in the middle of the wall height, on the wall
    T[0, 3] += MUG.inner_radius + MUG.wall / 2
    ik = inverse_kinematics(T, tcp=T_FLANGE_TCP, q_seed=Q_HOME)
    assert ik.success
    scene.set_q(ik.q)
    assert "mug0" in scene.collisions()


def test_render_size_and_speed(scene):
    import time

    scene.reset(0)
    img = scene.render(1 / 6)
    assert img.shape == (128, 213, 3) and img.dtype == np.uint8
    t = time.perf_counter()
    for _ in range(5):
        scene.render(1 / 6)
    assert (time.perf_counter() - t) / 5 < 0.2  # generous: shared CI cores


def test_mug_has_a_cavity(scene):
    scene.reset(0, n_mugs=1, n_clutter=0)
    body = scene.active_mugs[0]
    p = scene.p
    n_shapes = sum(
        len(p.getCollisionShapeData(body, link, physicsClientId=scene.client))
        for link in range(-1, p.getNumJoints(body, physicsClientId=scene.client))
    )
    assert n_shapes >= 1 + 16
    # a probe on the axis, inside the cavity, touches nothing; on the wall it does
    T = scene.mug_poses()[0]
    probe = p.createCollisionShape(p.GEOM_SPHERE, radius=0.01, physicsClientId=scene.client)
    sphere = p.createMultiBody(
        0, probe, basePosition=(T[:3, 3] + [0, 0, 0.05]).tolist(), physicsClientId=scene.client
    )
    try:
        assert not p.getClosestPoints(sphere, body, 0.0, physicsClientId=scene.client)
        for a in np.linspace(0, 2 * np.pi, 37):
            pos = T[:3, 3] + [
                (MUG.inner_radius + 0.003) * np.cos(a),
                (MUG.inner_radius + 0.003) * np.sin(a),
                0.05,
            ]
            p.resetBasePositionAndOrientation(
                sphere, pos.tolist(), [0, 0, 0, 1], physicsClientId=scene.client
            )
            assert p.getClosestPoints(sphere, body, 0.0, physicsClientId=scene.client), (
                f"no wall at {a:.2f} rad"
            )
    finally:
        p.removeBody(sphere, physicsClientId=scene.client)


#: sha1 of the default scene's frames (``SceneConfig()`` and ``SceneConfig(randomize=False)``), rendered
#: before the per-factor options existed: every option's default keeps the scene stream bit-identical
GOLDEN_FRAMES = {
    ("default", 11, None, None, "full"): "65bc40b72da8a2e4a71d87de2352dba063cfd8ec",
    ("default", 11, None, None, "crop"): "96fbd8d0e031b2b76ab37b596520a0799bbfa842",
    ("default", 2026, None, None, "full"): "e4bde20783d3144809cc976af445d3b3bc479c75",
    ("default", 2026, None, None, "crop"): "db2869e756cbc50d4102c68d8c68642a720cd46b",
    ("default", 5, 3, 5, "crop"): "d42b0cc5710946dc1fb2200b30248a7f34c0c9d7",
    ("fixed", 5, 3, 5, "crop"): "56d379b9fa8055c06602ac8de8abde06fdfab319",
}


def test_default_scene_frames_are_bit_identical_to_the_golden_hashes():
    import hashlib

    from lyrn_runtime.preprocess import CropResize
    from lyrn_runtime.sim.scene import SceneConfig, SimScene

    for kind, cfg in (("default", SceneConfig()), ("fixed", SceneConfig(randomize=False))):
        with SimScene(config=cfg) as s:
            cr = CropResize(s.camera.calib.crop, s.camera.calib.image_size, 128)
            for (k, seed, n_mugs, n_clutter, view), want in GOLDEN_FRAMES.items():
                if k != kind:
                    continue
                s.reset(seed, n_mugs=n_mugs, n_clutter=n_clutter)
                img = s.render(0.25) if view == "full" else s.camera.crop_frame(cr)
                assert hashlib.sha1(img.tobytes()).hexdigest() == want, (kind, seed, view)


def test_each_randomisation_factor_switches_off_on_its_own():
    from lyrn_runtime.sim.camera import Lighting
    from lyrn_runtime.sim.scene import SceneConfig, SimScene

    with SimScene() as ref:
        ref.reset(21, n_mugs=2)
        poses, lighting, rgba = ref.mug_poses(), ref.camera.lighting, ref.mug_colors()
    for off in ("randomize_colors", "randomize_texture", "randomize_light", "randomize_camera"):
        with SimScene(config=SceneConfig(**{off: False})) as s:
            s.reset(21, n_mugs=2)
            assert all(np.allclose(a, b) for a, b in zip(s.mug_poses(), poses, strict=True)), off
            assert (s.camera.lighting == Lighting()) == (off == "randomize_light")
            assert (s.camera.lighting == lighting) == (off != "randomize_light")
            assert (s.camera.T_base_cam is None) == (off == "randomize_camera")
            assert (s.mug_colors() == rgba) == (off != "randomize_colors")
    fixed = SceneConfig(mug_hue=(0.5, 0.5), mug_saturation=(1.0, 1.0), mug_value=(1.0, 1.0))
    with SimScene(config=fixed) as s:
        s.reset(21, n_mugs=2)  # a zero-width range fixes the factor: cyan mugs
        np.testing.assert_allclose(s.mug_colors()[0], (0.0, 1.0, 1.0, 1.0))
    for bad in ({"mug_value": (0.5, 0.2)}, {"light_ambient": (0.0, 1.5)}, {"camera_offset_rot": 0.5},
                {"mug_edge_band": 0.2}, {"mug_max_gap": 0.005}):
        with pytest.raises(ValueError):
            SceneConfig(**bad)


def _pushed(scene, body) -> float:
    """How far (m) ``body`` moves in 0.1 s under a 10 N horizontal push (friction holds a mug below
    about 2.4 N)."""
    p, c = scene.p, scene.client
    x0 = np.array(p.getBasePositionAndOrientation(body, physicsClientId=c)[0])
    for _ in range(50):
        p.applyExternalForce(body, -1, [10.0, 0.0, 0.0], x0.tolist(), p.WORLD_FRAME, physicsClientId=c)
        scene.step(1)
    return float(np.linalg.norm(np.array(p.getBasePositionAndOrientation(body, physicsClientId=c)[0]) - x0))


def test_parked_bodies_sleep_and_the_scene_stays_awake(scene):
    """Parked mugs and distractors are asleep (the solver skips them) while the scene's mugs stay awake
    after resting longer than Bullet's 2 s sleep delay, also when a reused pool body changes role."""
    for seed, n_mugs in ((3, 1), (4, 4), (5, 2)):
        scene.reset(seed, n_mugs=n_mugs)
        scene.step(int(3.0 / scene.config.time_step))  # at rest beyond the sleep delay
        assert _pushed(scene, scene.active_mugs[-1]) > 1e-3
        active = {cl.body for cl in scene.active_clutter}
        for body in scene.mug_pool[n_mugs:] + [cl.body for cl in scene.clutter_pool if cl.body not in active]:
            assert _pushed(scene, body) == 0.0
