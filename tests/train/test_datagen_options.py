"""Data generation's scene and image options: each changes what it says and nothing else, seeded.

Every variant is the default generator's config (``BASE``, the config of tests/train/test_datagen.py) with
one option set; samples of the same scene are compared against the default dataset's."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from lyrn_train.datagen import DatagenConfig, generate  # noqa: E402

BASE = DatagenConfig(preset="tiny", scenes=10, samples_per_scene=2, scenes_per_shard=2, seed=7)
LABELS = ("q", "V", "u", "T_base_goal", "n_instances", "ioc", "owner", "JtQJ", "followed", "scene_id",
          "split")


def _load_all(d):
    m = json.loads((Path(d) / "manifest.json").read_text())
    shards = [np.load(Path(d) / s["name"], allow_pickle=False) for s in m["shards"]]
    return m, {k: np.concatenate([z[k] for z in shards]) for k in shards[0].files}


def _generate(cfg, folder):
    generate(cfg, folder, workers=1, progress=False)
    return _load_all(folder)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return _generate(BASE, tmp_path_factory.mktemp("base"))[1]


def _same(a, b, keys, rows_a=slice(None), rows_b=slice(None)):
    for k in keys:
        np.testing.assert_array_equal(a[k][rows_a], b[k][rows_b], err_msg=k)


def test_an_option_at_its_default_keeps_the_digest_and_a_set_one_changes_it():
    assert replace(BASE, empty_fraction=0.0).digest() == BASE.digest()
    assert replace(BASE, empty_fraction=0.1).digest() != BASE.digest()
    with pytest.raises(ValueError, match="empty_fraction"):
        DatagenConfig(empty_fraction=1.5)


def test_empty_scenes_have_no_mug_no_label_and_leave_the_other_scenes_alone(base, tmp_path):
    m, a = _generate(replace(BASE, empty_fraction=0.5), tmp_path)
    assert m["config"]["empty_fraction"] == 0.5 and m["config_digest"] != BASE.digest()
    empty = a["n_instances"] == 0
    assert 0 < empty.sum() < len(empty)
    assert np.all(a["ioc"][empty] == 0) and np.all(a["owner"][empty] == -1)
    assert np.all(a["followed"][empty] == -1)
    for k in ("V", "u", "T_base_goal"):
        assert np.isnan(a[k][empty]).all(), k
    assert len(set(a["scene_id"][empty])) >= 1 and not np.array_equal(a["q"][empty][0], a["q"][empty][1])
    for scene in set(a["scene_id"][~empty].tolist()):  # scenes with mugs: the default's samples, bit for bit
        _same(a, base, (*LABELS, "image"), a["scene_id"] == scene, base["scene_id"] == scene)


def test_a_dataset_of_empty_scenes_loads_and_inspect_draws_no_owner(tmp_path):
    import cv2
    from click.testing import CliRunner

    from lyrn_runtime.cli import main
    from lyrn_train.dataset import LyrnDataset

    cfg = replace(BASE, empty_fraction=1.0, scenes=10, samples_per_scene=1)
    _, a = _generate(cfg, tmp_path / "d")
    assert np.all(a["n_instances"] == 0)
    ds = LyrnDataset(tmp_path / "d", "train")
    b = ds.batch(np.arange(len(ds)))
    assert float(b["ioc"].sum()) == 0.0 and float(b["V_cell"].abs().sum()) == 0.0
    out = tmp_path / "s.png"
    r = CliRunner().invoke(main, ["datagen", "inspect", str(tmp_path / "d"), "--index", "0", "-o", str(out)])
    assert r.exit_code == 0, r.output
    img, scale = cv2.imread(str(out)), 4
    plain = cv2.resize(cv2.cvtColor(a["image"][0], cv2.COLOR_RGB2BGR), (64 * scale, 64 * scale),
                       interpolation=cv2.INTER_NEAREST)
    off_grid = np.ones((64 * scale, 64 * scale), bool)
    off_grid[:: 8 * scale], off_grid[:, :: 8 * scale] = False, False
    off_grid[8 * scale - 1 :: 8 * scale], off_grid[:, 8 * scale - 1 :: 8 * scale] = False, False
    picture = img[: 64 * scale, : 64 * scale][off_grid].astype(int)
    assert np.abs(picture - plain[off_grid]).max() <= 1  # no owner shading


def _cells(box, S=8, cs=8.0):
    """(S, S) bool: the cells a box (x0, y0, x1, y1, input px) touches."""
    c = np.arange(S) * cs
    cols = (box[0] < c + cs) & (box[2] > c)
    rows = (box[1] < c + cs) & (box[3] > c)
    return rows[:, None] & cols[None, :]


def test_lookalikes_are_never_labelled_and_change_only_the_image(base, tmp_path):
    m, a = _generate(replace(BASE, lookalike_prob=1.0), tmp_path)
    assert m["config"]["lookalikes"]["count"] == [1, 3] and m["config_digest"] != BASE.digest()
    boxes = a["lookalike_box"]  # (N, 6, 4)
    placed = np.isfinite(boxes).all(-1)
    assert placed.any(axis=1).mean() >= 0.8
    unlabelled, same_q = 0, 0
    for n in range(len(a["q"])):
        ref = np.flatnonzero(base["scene_id"] == a["scene_id"][n])[0]
        _same(a, base, ("ioc", "owner", "n_instances"), n, ref)  # the mugs' labels, with look-alikes beside
        for box in boxes[n][placed[n]]:
            unlabelled += int((_cells(box) & (a["ioc"][n] == 0)).sum())
        match = np.flatnonzero((base["q"] == a["q"][n]).all(1))
        if match.size and placed[n].any():  # the same arm pose: the image changes where a look-alike stands
            same_q += 1
            _same(a, base, ("V", "u", "JtQJ"), n, match[0])
            diff = np.abs(a["image"][n].astype(int) - base["image"][match[0]]).sum(-1) > 30
            inside = np.zeros_like(diff)
            for x0, y0, x1, y1 in boxes[n][placed[n]].astype(int):
                inside[y0 : y1 + 1, x0 : x1 + 1] = True
            assert diff.any() and diff[inside].mean() > diff[~inside].mean()
    assert unlabelled > 0 and same_q > 0


def test_lookalikes_in_empty_scenes_stand_in_view_with_every_ioc_zero(tmp_path):
    la = replace(BASE.lookalikes, beside_prob=0.5)
    _, a = _generate(replace(BASE, empty_fraction=1.0, lookalike_prob=1.0, lookalikes=la), tmp_path)
    placed = np.isfinite(a["lookalike_box"]).all(-1)
    assert placed.any(axis=1).mean() >= 0.8 and np.all(a["ioc"] == 0) and np.all(a["owner"] == -1)


def test_training_lookalikes_anywhere_in_the_workspace_in_the_mug_colour_on_a_size_grid():
    from lyrn_runtime.sim.distractors import LookalikeConfig, in_crop, place_lookalikes
    from lyrn_runtime.sim.scene import SimScene

    cfg = LookalikeConfig(count=(3, 3), beside_prob=0.0, size_step=0.002)
    scene = SimScene()
    try:
        kinds, placed = set(), 0
        for seed in range(6):
            scene.reset(seed, n_mugs=seed % 2)
            handles = place_lookalikes(scene, cfg, np.random.default_rng([seed, 1]))
            placed += len(handles)
            assert len(handles) >= 1  # up to 6 distractors crowd the workspace
            ws = scene.config
            for h in handles:
                o, T = scene.objects[h], scene.object_pose(h)
                kinds.add(o.kind)
                assert ws.workspace_x[0] <= T[0, 3] <= ws.workspace_x[1]
                assert ws.workspace_y[0] <= T[1, 3] <= ws.workspace_y[1]
                assert in_crop(scene, T[:3, 3]) and o.rgba == scene.mug_color()
                assert np.allclose(np.asarray(o.size) / 0.002, np.round(np.asarray(o.size) / 0.002))
            assert not scene.in_collision() and len(scene.mug_goals()) == seed % 2
        assert len(kinds) >= 3 and placed >= 12
    finally:
        scene.close()
    with pytest.raises(ValueError, match="beside_prob"):
        LookalikeConfig(beside_prob=1.5)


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


def test_the_robust_profile_holds_its_documented_values():
    r = DatagenConfig.from_profile("robust")
    assert (r.profile, r.empty_fraction, r.lookalike_prob, r.lookalikes.count, r.ioc_view) == (
        "robust", 0.10, 0.5, (1, 3), "render")
    sc = r.scene
    assert np.degrees(sc.camera_perturb_rot) == pytest.approx(2.0) and sc.camera_perturb_pos == 0.02
    assert sc.noise_textures and sc.randomize_camera and sc.light_dir_z == (0.15, 1.5)
    assert r.occluders.prob == 0.2 and (r.sensor.blur_prob, r.sensor.noise_prob, r.sensor.jpeg_prob) == (
        0.3, 0.5, 0.5)
    assert DatagenConfig.from_profile("default") == DatagenConfig()
    assert DatagenConfig.from_profile("robust", empty_fraction=0.3).empty_fraction == 0.3
    with pytest.raises(ValueError, match="profile"):
        DatagenConfig.from_profile("sturdy")


def test_lyrn_datagen_profile_robust_is_seeded_and_self_describing(tmp_path):
    import hashlib

    from click.testing import CliRunner

    from lyrn_runtime.cli import main

    args = ["datagen", "--preset", "tiny", "--scenes", "10", "--samples-per-scene", "2", "--seed", "7",
            "--scenes-per-shard", "5", "--profile", "robust"]
    runs = []
    for name in ("a", "b"):
        r = CliRunner().invoke(main, [*args, "--out", str(tmp_path / name)])
        assert r.exit_code == 0, r.output
        runs.append(_load_all(tmp_path / name))
    (m, a), (_, b) = runs
    assert m["config"]["profile"] == "robust" and m["config"]["scene"]["noise_textures"]
    assert m["config"]["ioc_view"] == "render" and m["config"]["sensor"]["jpeg_prob"] == 0.5
    assert m["config_digest"] == DatagenConfig.from_profile(
        "robust", preset="tiny", scenes=10, samples_per_scene=2, seed=7, scenes_per_shard=5).digest()
    assert set(a) >= {"lookalike_box", "camera_error", "occluder", "sensor"}
    for k in a:  # same seed, same arrays and same shard files
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    for sh in m["shards"]:
        assert hashlib.sha1((tmp_path / "a" / sh["name"]).read_bytes()).digest() == hashlib.sha1(
            (tmp_path / "b" / sh["name"]).read_bytes()).digest()
    r = CliRunner().invoke(main, [*args[:-2], "--empty-fraction", "1", "--camera-perturb-deg", "1.5",
                                  "--camera-perturb-cm", "1", "--out", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    m, c = _load_all(tmp_path / "c")
    assert m["config"]["profile"] == "default" and np.all(c["n_instances"] == 0)
    assert m["config"]["scene"]["camera_perturb_pos"] == pytest.approx(0.01)
    assert np.all(c["camera_error"][:, 0] <= 1.5 + 1.0) and "lookalike_box" not in c  # + the jitter


def test_the_lookalikes_shift_keeps_its_scenes():
    """The shift and the training data share ``place_lookalikes``; the shift's scenes stay fixed: its
    look-alikes (kind, handle, size, position to 1 um) for four seeds, against their golden hash."""
    import hashlib

    from lyrn_train.shifts import get_shift

    s = get_shift("lookalikes").scene_factory()
    try:
        rows = []
        for seed in range(4):
            s.reset(seed, n_mugs=1 + seed % 4)
            for h in s.lookalikes:
                o, T = s.objects[h], s.object_pose(h)
                rows.append([o.kind, o.handle, [round(v, 6) for v in o.size],
                             [round(float(v), 6) for v in T[:2, 3]]])
    finally:
        s.close()
    assert len(rows) == 9
    assert hashlib.sha1(json.dumps(rows).encode()).hexdigest() == "f40fc8b5f6bdcde94ed4c64e6e7dcf5dc99cf166"
