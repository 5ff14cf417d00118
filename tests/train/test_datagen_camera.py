"""The rendering camera's perturbation (``SceneConfig.camera_perturb_*``) and ``ioc_view``: the frames
move and the labels stay the calibration's, or, with ``ioc_view="render"``, the IoC follows the rendering
camera."""

from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("pybullet")

from _datagen_variants import BASE, LABELS, _generate, _same  # noqa: E402

from lyrn_train.datagen import DatagenConfig  # noqa: E402


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return _generate(BASE, tmp_path_factory.mktemp("base"))[1]


CAM_DEG, CAM_M = 2.0, 0.02
CAM = dict(camera_perturb_rot=float(np.radians(CAM_DEG)), camera_perturb_pos=CAM_M)


def test_scene_camera_perturbation_is_bounded_seeded_and_leaves_the_scene_alone():
    from lyrn_runtime.sim.scene import SceneConfig, SimScene
    from lyrn_train.datagen import pose_error

    scene, plain = SimScene(config=SceneConfig(randomize_camera=False, **CAM)), SimScene()
    try:
        errors = []
        for seed in range(12):
            scene.reset(seed, n_mugs=2)
            plain.reset(seed, n_mugs=2)
            pairs = zip(scene.mug_poses(), plain.mug_poses(), strict=True)
            assert all(np.array_equal(a, b) for a, b in pairs)
            assert scene.camera.lighting == plain.camera.lighting
            errors.append(pose_error(scene.camera.calib.T_base_cam, scene.camera.T_base_cam))
            T = scene.camera.T_base_cam
            scene.reset(seed, n_mugs=2)
            assert np.array_equal(T, scene.camera.T_base_cam)
        rot, pos = np.array(errors).T
        assert rot.max() <= CAM_DEG + 1e-9 and pos.max() <= CAM_M + 1e-12
        assert rot.max() > 0.6 * CAM_DEG and pos.max() > 0.6 * CAM_M and rot.min() < 0.5 * CAM_DEG
    finally:
        scene.close()
        plain.close()
    with pytest.raises(ValueError, match="perturbation"):
        SceneConfig(camera_perturb_rot=0.2)


def _outside(seen, box) -> float:
    """How far (px) the box ``seen`` sticks out of ``box`` (both (x0, y0, x1, y1))."""
    return float(max(box[0] - seen[0], box[1] - seen[1], seen[2] - box[2], seen[3] - box[3], 0.0))


def test_the_perturbed_camera_moves_the_mug_in_the_image_and_render_view_boxes_follow_it():
    from lyrn_runtime.preprocess import CropResize, preprocess
    from lyrn_runtime.sim.scene import SceneConfig, SimScene
    from lyrn_train.labels import mug_box_input

    scene = SimScene(config=SceneConfig(randomize_camera=False, **CAM))
    try:
        cal = scene.camera.calib
        cr = CropResize(cal.crop, cal.image_size, 128)
        outside = []
        for seed in range(6):
            scene.reset(seed, n_mugs=1, n_clutter=0)
            T = scene.mug_poses()[0]
            with_mug = preprocess(scene.camera.crop_frame(cr), cr).astype(int)
            away = T.copy()
            away[0, 3] += 5.0
            scene.move_mug(0, away)
            ys, xs = np.nonzero(np.abs(with_mug - preprocess(scene.camera.crop_frame(cr), cr)).sum(-1) > 30)
            seen = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
            outside.append([_outside(seen, mug_box_input(cal.K, scene.camera.T_base_cam, T, cr)),
                            _outside(seen, mug_box_input(cal.K, cal.T_base_cam, T, cr))])
        render, calib = np.array(outside).T  # the mug as seen, outside its box through either camera
        assert render.max() <= 1.0 and (calib > 1.5).sum() >= 3
    finally:
        scene.close()


def test_camera_perturbation_moves_the_image_and_no_label(base, tmp_path):
    from lyrn_runtime.sim.scene import SceneConfig

    m, a = _generate(replace(BASE, scene=SceneConfig(**CAM)), tmp_path)
    assert m["config"]["scene"]["camera_perturb_pos"] == CAM_M and m["config_digest"] != BASE.digest()
    _same(a, base, LABELS)  # ioc_view "calibration": the IoC too
    moved = np.abs(a["image"].astype(int) - base["image"]).mean(axis=(1, 2, 3))
    assert np.all(moved > 1.0) and np.all(a["camera_error"][:, 0] > 0)


def test_ioc_view_render_projects_the_ioc_through_the_rendering_camera(base, tmp_path):
    from lyrn_runtime.preprocess import CropResize
    from lyrn_runtime.sim.scene import SceneConfig, SimScene
    from lyrn_train.labels import ioc_and_owner, mug_box_input
    from lyrn_train.sampling import scene_seed

    cfg = replace(BASE, scene=SceneConfig(**CAM), ioc_view="render")
    _, a = _generate(cfg, tmp_path)
    _same(a, base, ("q", "V", "u", "T_base_goal", "JtQJ", "n_instances", "followed", "scene_id"))
    assert (a["ioc"] != base["ioc"]).any()
    scene = SimScene(config=cfg.scene)
    try:
        cal = scene.camera.calib
        cr = CropResize(cal.crop, cal.image_size, 64)
        for n in (0, 9):
            scene.reset(scene_seed(BASE.seed, int(a["scene_id"][n])), n_mugs=int(a["n_instances"][n]))
            T_render = scene.camera.T_base_cam
            boxes = np.array([mug_box_input(cal.K, T_render, T, cr) for T in scene.mug_poses()])
            ioc, owner = ioc_and_owner(boxes, 64, 8)
            np.testing.assert_array_equal(a["ioc"][n], ioc)
            np.testing.assert_array_equal(a["owner"][n], owner)
    finally:
        scene.close()
    with pytest.raises(ValueError, match="ioc_view"):
        DatagenConfig(ioc_view="camera")
