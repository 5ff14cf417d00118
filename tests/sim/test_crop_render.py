"""Crop-only rendering: the simulator's crop frame against the full frame through the runtime's own
preprocessing, in pixels and in the shipped network's outputs; its geometry; data generation's labels."""

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from lyrn_runtime.preprocess import CropResize, preprocess  # noqa: E402
from lyrn_runtime.sim.camera import crop_frame_layout, network_render_scale  # noqa: E402

MODEL = Path(__file__).resolve().parents[2] / "exports" / "lyrn-edge.onnx"
SEEDS = (0, 1, 2, 3)

# Tolerances, measured on SEEDS with 3 mugs at Q_HOME (crop-only against the full frame at
# network_render_scale through preprocess), with margin. For scale: two full-frame render scales
# (0.175 against 1/6) differ by a mean 1.9-3.4 grey levels and by up to 0.014 in V and 0.16 rad/s in u.
MAD_MAX = 3.5  # grey levels, mean over pixels and channels (measured 1.5-2.6)
V_MAX, V_MEAN = 0.015, 0.003  # |dV| over cells with IoC > 0.6 in both (measured max 0.0057, mean <= 0.0007)
U_MAX, U_MEAN = 0.3, 0.02  # rad/s, |du| over those cells (measured max 0.18, mean <= 0.0065)
MASK_XOR_MAX = 4  # cells of 256 where only one frame has IoC > 0.6 (measured <= 3)
MASK_JACCARD_MIN = 0.9  # (measured >= 0.93)


def _cr(scene, input_size: int = 128) -> CropResize:
    return CropResize(scene.calib.crop, scene.calib.image_size, input_size)


def _pair(scene, cr: CropResize) -> tuple[np.ndarray, np.ndarray]:
    """(full-frame network image, crop-only network image), both through ``preprocess``."""
    full = preprocess(scene.render(network_render_scale(cr.input_size, cr.crop[2])), cr)
    return full, preprocess(scene.camera.crop_frame(cr), cr)


def test_network_render_scale():
    assert network_render_scale(128, 768) == pytest.approx(1.05 * 128 / 768)
    assert network_render_scale(416, 768) == pytest.approx(1.05 * 416 / 768)
    assert network_render_scale(8, 768) == 0.1 and network_render_scale(1000, 768) == 1.0


@pytest.mark.parametrize("input_size", [128, 64])
def test_crop_frame_is_preprocessed_to_the_rendered_crop(scene, input_size):
    """The crop frame has the calibrated aspect; preprocess's crop is exactly the rendered crop (a
    same-size copy), and everything outside it is black."""
    scene.reset(0, n_mugs=2)
    cr = _cr(scene, input_size)
    frame = scene.camera.crop_frame(cr)
    (W, H), (x0, y0, w, h) = crop_frame_layout(cr)
    assert frame.shape == (H, W, 3) and (w, h) == (input_size, input_size)
    crop = scene.camera.render_crop(cr)
    np.testing.assert_array_equal(preprocess(frame, cr), crop[:, :, ::-1])
    outside = frame.copy()
    outside[y0 : y0 + h, x0 : x0 + w] = 0
    assert not outside.any() and crop.std() > 5


def test_crop_render_matches_full_frame(scene):
    for seed in SEEDS:
        scene.reset(seed, n_mugs=3)
        full, crop = _pair(scene, _cr(scene))
        mad = np.abs(full.astype(int) - crop.astype(int)).mean()
        assert mad < MAD_MAX, f"seed {seed}: mean |difference| {mad:.2f} grey levels"


def test_crop_marker_projects_to_K_R_t(scene):
    """A small sphere at a known base point lands within 1 px of K [R|t] X mapped into the crop."""
    p, c = scene.p, scene.client
    scene.reset(0, n_mugs=1, n_clutter=0)
    scene.camera.T_base_cam = None  # no jitter: the calibration pose
    cal, cr = scene.calib, _cr(scene)
    X = np.array([0.05, -0.45, 0.02])
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.006, rgbaColor=[1, 0, 1, 1], physicsClientId=c)
    body = p.createMultiBody(0, -1, vis, basePosition=X.tolist(), physicsClientId=c)
    scene.set_q(np.array([0.0, -2.5, 1.0, -1.0, -1.0, 0.0]))  # arm out of the way
    try:
        a = scene.camera.render_crop(cr).astype(int)
        p.changeVisualShape(body, -1, rgbaColor=[0, 0, 0, 0], physicsClientId=c)
        b = scene.camera.render_crop(cr).astype(int)
    finally:
        p.removeBody(body, physicsClientId=c)
    vs, us = np.nonzero(np.abs(a - b).sum(axis=2) > 30)
    assert len(us) > 3
    x0, y0, w, h = cal.crop
    u, v = cal.project(X[None])[0]
    expected = ((u - x0 + 0.5) * cr.input_size / w - 0.5, (v - y0 + 0.5) * cr.input_size / h - 0.5)
    assert abs(us.mean() - expected[0]) < 1.0 and abs(vs.mean() - expected[1]) < 1.0


def test_parked_bodies_are_hidden_without_changing_pixels(scene):
    """Parked bodies are transparent (TinyRenderer skips them); showing them changes no pixel."""
    scene.reset(2, n_mugs=1, n_clutter=1)
    hidden = scene.render(0.2)
    for body in scene.mug_pool[1:]:
        scene.mug_model.set_color(body, (0.5, 0.5, 0.5, 1.0))
    for cl in scene.clutter_pool:
        if cl not in scene.active_clutter:
            scene.p.changeVisualShape(cl.body, -1, rgbaColor=(0.5, 0.5, 0.5, 1), physicsClientId=scene.client)
    np.testing.assert_array_equal(hidden, scene.render(0.2))
    scene.reset(2, n_mugs=1, n_clutter=1)
    np.testing.assert_array_equal(hidden, scene.render(0.2))


def test_read_serves_the_network_view(scene):
    """``read`` gives crop frames whose border counts frames (so that the frozen-camera monitor sees
    successive live frames differ with the arm outside the crop) and full frames on request."""
    from lyrn_runtime.camera import FrozenFrameDetector

    scene.reset(1)
    cr = _cr(scene)
    scene.camera.set_network_view(cr)
    (_, (x0, y0, w, h)), detector = crop_frame_layout(cr), FrozenFrameDetector(frames=3)
    for k in range(5):
        frame, t = scene.camera.read()
        assert frame[0, 0, 0] == round(t * scene.camera.fps) % 256 and frame[-1, -1, 2] == frame[0, 0, 0]
        np.testing.assert_array_equal(frame[y0 : y0 + h, x0 : x0 + w], scene.camera.render_crop(cr))
        np.testing.assert_array_equal(preprocess(frame, cr), preprocess(scene.camera.crop_frame(cr), cr))
        assert not detector.update(frame, np.array([0.01 * k, 0.0, 0.0]))  # the arm "moves" 4 cm
        scene.step(int(round(0.02 / scene.config.time_step)))
    assert all(detector.update(frame, np.array([0.1, 0.0, 0.0])) is (i >= 2) for i in range(4))
    scene.camera.set_network_view(cr, crop_only=False)
    frame, _ = scene.camera.read()
    assert scene.camera.crop_view is None and scene.camera.scale == network_render_scale(128, cr.crop[2])
    np.testing.assert_array_equal(frame, scene.render(scene.camera.scale))
    scene.camera.scale = 1.0


@pytest.mark.skipif(not MODEL.exists(), reason="needs the shipped model exports/lyrn-edge.onnx")
def test_network_outputs_agree(scene):
    """The shipped network on both frames: V and u on the cells with IoC > 0.6, and those masks."""
    pytest.importorskip("onnxruntime")
    from lyrn_runtime.policy import Policy

    policy = Policy.load(MODEL, threads=1)
    cr = policy.meta.crop_resize
    for seed in SEEDS:
        scene.reset(seed, n_mugs=3)
        q = scene.get_q()
        (ia, Va, ua), (ib, Vb, ub) = (policy.infer(img, q) for img in _pair(scene, cr))
        ma, mb = ia > policy.ioc_threshold, ib > policy.ioc_threshold
        both = ma & mb
        assert both.sum() >= 10, f"seed {seed}: {both.sum()} cells above the threshold in both"
        dV, du = np.abs(Va - Vb)[both], np.abs(ua - ub)[both]
        msg = f"seed {seed}: |dV| max {dV.max():.4f} mean {dV.mean():.4f}, |du| max {du.max():.3f}"
        assert dV.max() < V_MAX and dV.mean() < V_MEAN, msg
        assert du.max() < U_MAX and du.mean() < U_MEAN, msg
        assert (ma ^ mb).sum() <= MASK_XOR_MAX and both.sum() / (ma | mb).sum() >= MASK_JACCARD_MIN


def test_datagen_labels_unchanged_by_crop_rendering():
    """Data generation with crop-only frames: every label identical to the full-frame path's, the
    images within the pixel tolerance."""
    pytest.importorskip("torch")
    from lyrn_train.datagen import DatagenConfig, SceneSampler

    sampler = SceneSampler(DatagenConfig(preset="edge", scenes=2, samples_per_scene=3, seed=5))
    assert sampler.crop_only
    crop = sampler.scene_samples(1)
    sampler.crop_only = False
    full = sampler.scene_samples(1)
    sampler.scene.close()
    assert len(crop) == len(full) == 3
    for a, b in zip(crop, full, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            if k != "image":
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert np.abs(a["image"].astype(int) - b["image"].astype(int)).mean() < MAD_MAX
