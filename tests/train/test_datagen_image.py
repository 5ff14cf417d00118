"""Image options of data generation: noise textures, occluders and sensor effects (blur, noise, JPEG)
change the image and no label, seeded."""

from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("pybullet")

from _datagen_variants import BASE, LABELS, _generate, _same  # noqa: E402


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return _generate(BASE, tmp_path_factory.mktemp("base"))[1]


def test_noise_textures_change_the_frames_seeded_and_follow_the_texture_switch():
    from lyrn_runtime.preprocess import CropResize
    from lyrn_runtime.sim.scene import SceneConfig, SimScene

    noisy, plain = SimScene(config=SceneConfig(noise_textures=True)), SimScene()
    off = SimScene(config=SceneConfig(noise_textures=True, randomize_texture=False))
    ref = SimScene(config=SceneConfig(randomize_texture=False))
    try:
        cr = CropResize(plain.camera.calib.crop, plain.camera.calib.image_size, 64)
        for seed in (1, 2, 3):
            frames = []
            for s in (noisy, plain, off, ref):
                s.reset(seed, n_mugs=2)
                frames.append(s.camera.crop_frame(cr))
            assert not np.array_equal(frames[0], frames[1]) and np.array_equal(frames[2], frames[3])
            pairs = zip(noisy.mug_poses(), plain.mug_poses(), strict=True)
            assert all(np.array_equal(a, b) for a, b in pairs)
            assert noisy.camera.lighting == plain.camera.lighting
            noisy.reset(seed, n_mugs=2)
            assert np.array_equal(noisy.camera.crop_frame(cr), frames[0])
    finally:
        for s in (noisy, plain, off, ref):
            s.close()


def test_noise_textures_change_the_image_and_no_label(base, tmp_path):
    from lyrn_runtime.sim.scene import SceneConfig

    _, a = _generate(replace(BASE, scene=SceneConfig(noise_textures=True)), tmp_path)
    _same(a, base, LABELS)
    changed = np.abs(a["image"].astype(int) - base["image"]).sum(-1) > 30
    assert changed.mean(axis=(1, 2)).mean() > 0.2


def test_sensor_effects_are_seeded_bounded_and_off_by_probability():
    from lyrn_train.degrade import SensorConfig, apply_sensor

    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    img = np.ascontiguousarray(np.repeat(np.repeat(img[::8, ::8], 8, 0), 8, 1))  # blocks: blur shows
    on = SensorConfig(blur_prob=1.0, noise_prob=1.0, jpeg_prob=1.0)
    a, pa = apply_sensor(img, on, np.random.default_rng(1))
    b, pb = apply_sensor(img, on, np.random.default_rng(1))
    assert np.array_equal(a, b) and pa == pb and not np.array_equal(a, img)
    assert on.blur_sigma[0] <= pa[0] <= on.blur_sigma[1] and on.noise_std[0] <= pa[1] <= on.noise_std[1]
    assert on.jpeg_quality[0] <= pa[2] <= on.jpeg_quality[1]
    same, p0 = apply_sensor(img, SensorConfig(), np.random.default_rng(1))
    assert np.array_equal(same, img) and p0 == (0.0, 0.0, 0.0) and same is not img
    blurred, _ = apply_sensor(img, SensorConfig(blur_prob=1.0), np.random.default_rng(2))
    def edges(x):
        return np.abs(np.diff(x.astype(int), axis=1)).mean()

    assert edges(blurred) < edges(img)
    with pytest.raises(ValueError, match="noise_prob"):
        SensorConfig(noise_prob=2.0)


def test_occluders_and_sensor_change_only_the_image(base, tmp_path):
    from lyrn_runtime.preprocess import CropResize
    from lyrn_runtime.sim.scene import SimScene
    from lyrn_train.degrade import OccluderConfig, SensorConfig, box_cover
    from lyrn_train.labels import mug_box_input
    from lyrn_train.sampling import scene_seed

    occ = OccluderConfig(prob=1.0)
    m, a = _generate(replace(BASE, occluders=occ), tmp_path / "occ")
    scene = SimScene()
    cal = scene.camera.calib
    cr = CropResize(cal.crop, cal.image_size, 64)
    _same(a, base, LABELS)
    assert m["config"]["occluders"]["prob"] == 1.0
    for n in range(len(a["q"])):
        box = a["occluder"][n]
        assert occ.area[0] - 1e-6 <= (box[2] - box[0]) * (box[3] - box[1]) <= occ.area[1] + 1e-6
        x0, y0, x1, y1 = np.rint(box * 64).astype(int)
        diff = np.any(a["image"][n] != base["image"][n], axis=2)
        outside = diff.copy()
        outside[y0:y1, x0:x1] = False
        assert not outside.any() and diff.any()
        scene.reset(scene_seed(BASE.seed, int(a["scene_id"][n])), n_mugs=int(a["n_instances"][n]))
        for T in scene.mug_poses():  # at most max_mug_cover of any mug's box
            assert box_cover(box, mug_box_input(cal.K, cal.T_base_cam, T, cr) / 64) <= occ.max_mug_cover
    scene.close()
    sensor = SensorConfig(blur_prob=0.5, noise_prob=0.5, jpeg_prob=0.5)
    _, s = _generate(replace(BASE, sensor=sensor), tmp_path / "sensor")
    _same(s, base, LABELS)
    applied = (s["sensor"] > 0).any(axis=1)
    assert applied.any() and not applied.all()
    changed = np.array([not np.array_equal(s["image"][n], base["image"][n]) for n in range(len(s["q"]))])
    np.testing.assert_array_equal(changed, applied)
