"""The composed frame (cached backdrop of the static bodies + the other bodies) against TinyRenderer's
render of the whole scene, bit for bit; restoring the hidden bodies' looks; the cases it refuses."""

import numpy as np
import pytest

pytest.importorskip("pybullet")

from lyrn_runtime.kinematics import Q_HOME  # noqa: E402
from lyrn_runtime.preprocess import CropResize  # noqa: E402
from lyrn_runtime.sim.scene import SimScene  # noqa: E402
from lyrn_runtime.sim.scene_config import SceneConfig  # noqa: E402


def _whole(scene, fn):
    """``fn()`` rendered with the backdrop off (TinyRenderer on the whole scene)."""
    b, scene.camera.backdrop = scene.camera.backdrop, None
    try:
        return fn()
    finally:
        scene.camera.backdrop = b


def _poses(rng, n):
    """Arm configurations from home to low over the table (the gripper near mugs and the table top)."""
    for _ in range(n):
        yield Q_HOME + rng.normal(0, 0.35, 6) * np.array([1.0, 0.8, 0.8, 1.0, 1.0, 1.0])


def _check(scene, cr, rng, frames=6):
    for q in _poses(rng, frames):
        scene.set_q(q)
        composed = scene.camera.render_crop(cr)
        assert np.array_equal(composed, _whole(scene, lambda: scene.camera.render_crop(cr)))
    full = scene.render(0.2)
    assert np.array_equal(full, _whole(scene, lambda: scene.render(0.2)))


def test_composed_frames_equal_whole_renders():
    """Default scenes, 1-4 mugs with clutter, the crop and a full frame, the arm anywhere over the table,
    a mug lifted, pushed and tilted in the fingers' place, an object added mid-scene."""
    rng = np.random.default_rng(0)
    with SimScene() as scene:
        cr = CropResize(scene.calib.crop, scene.calib.image_size, 128)
        for seed in range(6):
            scene.reset(seed)
            _check(scene, cr, rng)
            T = scene.mug_poses()[0]
            T[2, 3] += 0.06  # lifted
            scene.move_mug(0, T)
            _check(scene, cr, rng, frames=2)
            T[:3, :3] = T[:3, :3] @ np.array([[1, 0, 0], [0, 0.94, -0.34], [0, 0.34, 0.94]])  # tilted
            scene.move_mug(0, T)
            _check(scene, cr, rng, frames=2)
        T = np.eye(4)
        T[:3, 3] = [0.05, -0.55, scene.calib.table_height]
        scene.add_object("cylinder", T, rgba=(0.2, 0.5, 0.8, 1.0))
        _check(scene, cr, rng, frames=2)


def test_composed_frames_equal_whole_renders_robust_looks():
    """Noise textures on the table, floor, wall and distractors, random lighting, a perturbed camera."""
    from lyrn_train.datagen_config import PROFILES

    rng = np.random.default_rng(1)
    with SimScene(config=PROFILES["robust"]["scene"]) as scene:
        cr = CropResize(scene.calib.crop, scene.calib.image_size, 128)
        for seed in range(4):
            scene.reset(seed)
            _check(scene, cr, rng, frames=3)


def test_hiding_restores_every_look():
    """A whole render after composed frames equals one before: the hidden bodies got their colours back."""
    with SimScene(config=SceneConfig()) as scene:
        cr = CropResize(scene.calib.crop, scene.calib.image_size, 128)
        scene.reset(3)
        before = _whole(scene, lambda: scene.camera.render_crop(cr))
        shapes = [scene.p.getVisualShapeData(b, physicsClientId=scene.client)
                  for b in range(scene.p.getNumBodies(physicsClientId=scene.client))]
        for _ in range(3):
            scene.camera.render_crop(cr)
        after = _whole(scene, lambda: scene.camera.render_crop(cr))
        assert np.array_equal(before, after)
        assert shapes == [scene.p.getVisualShapeData(b, physicsClientId=scene.client)
                          for b in range(scene.p.getNumBodies(physicsClientId=scene.client))]


def test_mixed_colour_links_and_shadows_render_whole():
    """A link whose shapes differ in colour cannot be hidden and restored: the frame is the whole render
    and the link keeps its colours. With shadows the frame is the whole render too."""
    with SimScene() as scene:
        p, c = scene.p, scene.client
        cr = CropResize(scene.calib.crop, scene.calib.image_size, 128)
        scene.reset(2)
        vis = p.createVisualShapeArray(
            [p.GEOM_BOX, p.GEOM_SPHERE], halfExtents=[[0.02, 0.02, 0.02], [0, 0, 0]], radii=[0, 0.02],
            rgbaColors=[[1, 0, 0, 1], [0, 1, 0, 1]], visualFramePositions=[[0, 0, 0], [0.04, 0, 0]],
            physicsClientId=c)
        body = p.createMultiBody(0, -1, vis, basePosition=[0.0, -0.5, scene.calib.table_height + 0.05],
                                 physicsClientId=c)
        assert scene.camera.backdrop.render(("k",), lambda flags: None) is None
        whole = _whole(scene, lambda: scene.camera.render_crop(cr))
        assert np.array_equal(scene.camera.render_crop(cr), whole)
        assert [v[7] for v in p.getVisualShapeData(body, physicsClientId=c)] == [(1, 0, 0, 1), (0, 1, 0, 1)]
        p.removeBody(body, physicsClientId=c)
        scene.camera.lighting.shadow = True
        try:
            assert np.array_equal(scene.camera.render_crop(cr),
                                  _whole(scene, lambda: scene.camera.render_crop(cr)))
        finally:
            scene.camera.lighting.shadow = False


def test_backdrop_is_drawn_once_per_view():
    """One backdrop per reset and view: frames of one view reuse it, another view draws its own and both
    stay (a video beside the network's crop), a reset forgets them."""
    with SimScene() as scene:
        cr = CropResize(scene.calib.crop, scene.calib.image_size, 128)
        scene.reset(1)
        bd = scene.camera.backdrop
        scene.camera.render_crop(cr)
        scene.set_q(Q_HOME + 0.1)
        scene.camera.render_crop(cr)
        assert bd.drawn == 1
        scene.render(0.2)
        scene.camera.render_crop(cr)
        scene.render(0.2)
        assert bd.drawn == 2
        scene.reset(2)
        scene.camera.render_crop(cr)
        assert bd.drawn == 3


def test_depth_order_recovers_the_z_buffer_order():
    """``returned_depth`` folds many clip z values into one returned depth; ``depth_order`` orders two
    returned depths exactly when their preimages do not share a value, and says 0 when they do."""
    from lyrn_runtime.sim.backdrop import _clip_z, depth_order, pybullet_near_far, returned_depth
    from lyrn_runtime.sim.camera import gl_projection

    K = np.array([[120.0, 0, 64], [0, 120.0, 64], [0, 0, 1]])
    near, far = pybullet_near_far(gl_projection(K, (128, 128)).T.reshape(-1).tolist())
    assert abs(near - 0.02) < 1e-7 and abs(far - 5.0) < 1e-4
    z = np.float32(1.2)
    zs = (np.array(z, np.float32).view(np.int32) + np.arange(-3000, 3000, dtype=np.int32)).view(np.float32)
    d = returned_depth(zs, near, far)
    assert np.all(np.isfinite(d))
    np.testing.assert_allclose(_clip_z(d.astype(np.float64), near, far), zs, rtol=2e-5)
    assert 10 < np.unique(d).size < 600  # about 50 clip z values per returned depth here
    a, b = d[100], d[-100]  # nearer, farther: thousands of clip z values apart
    assert a < b
    assert depth_order(np.array([a, b, a]), np.array([b, a, a]), near, far).tolist() == [-1, 1, 0]
    nxt = np.nextafter(a, np.float32(2))  # one returned-depth step: the preimages may interleave
    assert depth_order(np.array([a]), np.array([nxt]), near, far)[0] in (-1, 0)
    assert depth_order(np.array([np.float32(0.2)]), np.array([np.float32(0.2)]), near, far)[0] == 0


def test_ties_are_ordered_and_equal_whole_renders():
    """Frames where a resting mug meets the table within ``DEPTH_TIE``: ordered by ``depth_order`` and
    composed, bit-identical to whole renders."""
    rng = np.random.default_rng(5)
    with SimScene() as scene:
        cr = CropResize(scene.calib.crop, scene.calib.image_size, 128)
        bd = scene.camera.backdrop
        for seed in range(6):
            scene.reset(seed)
            _check(scene, cr, rng, frames=4)
        assert bd.ordered > 0, (bd.composed, bd.whole)
