"""The shift suite: each shift changes what it says (scene-level checks, no policy), the no-motion judge, and
shifted closed-loop trajectories end to end with the shipped model."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from lyrn_runtime.loop import LoopResult  # noqa: E402
from lyrn_runtime.objects import MUG  # noqa: E402
from lyrn_runtime.sim.judge import NoMotionConfig, judge_no_motion  # noqa: E402
from lyrn_runtime.sim.scene import SceneConfig, SimScene  # noqa: E402
from lyrn_train.closed_loop import trajectories  # noqa: E402
from lyrn_train.labels import project_points  # noqa: E402
from lyrn_train.shifts import (  # noqa: E402
    SHIFTS,
    OccludedCamera,
    draw_occluder,
    get_shift,
    in_crop,
    shifted_protocol,  # noqa: E402
)

MODEL = Path(__file__).resolve().parents[2] / "exports" / "lyrn-edge.onnx"
SEEDS = (101, 202, 303)


@pytest.fixture(scope="module")
def plain():
    s = SimScene()
    yield s
    s.close()


def _scene(name):
    return get_shift(name).scene_factory()


def test_shifted_protocols_keep_40_scenes_and_fix_the_mug_count_where_stated():
    for name in SHIFTS:
        trs = trajectories(shifted_protocol("table3", name))
        assert len(trs) == 400 and len({t.scene for t in trs}) == 40, name
        counts = {t.n_mugs for t in trs}
        assert counts == {"packed": {4}, "empty": {0}}.get(name, {1, 2, 3, 4}), name
    assert len(trajectories(shifted_protocol("dynamic", "far"))) == 40
    with pytest.raises(ValueError, match="empty"):
        shifted_protocol("dynamic", "empty")
    with pytest.raises(ValueError, match="empty"):
        shifted_protocol("dev-dynamic", "empty")
    assert len(trajectories(shifted_protocol("dev", "empty"))) == 80
    assert {t.n_mugs for t in trajectories(shifted_protocol("dev", "packed"))} == {4}


def test_colour_and_light_change_the_frame_not_the_placement(plain):
    import colorsys

    from lyrn_runtime.preprocess import CropResize

    for name in ("colour", "light"):
        s = _scene(name)
        try:
            for seed in SEEDS:
                s.reset(seed, n_mugs=2)
                plain.reset(seed, n_mugs=2)
                assert all(np.allclose(a, b) for a, b in zip(s.mug_poses(), plain.mug_poses(), strict=True))
                cr = CropResize(s.camera.calib.crop, s.camera.calib.image_size, 128)  # the network's view
                diff = np.abs(s.camera.crop_frame(cr).astype(int) - plain.camera.crop_frame(cr)).sum(axis=2)
                assert (diff > 30).mean() > 0.01, (name, seed)
                if name == "colour":
                    h, sat, v = colorsys.rgb_to_hsv(*s.mug_colors()[0][:3])
                    assert 0.08 - 1e-9 <= v <= 0.3 + 1e-9  # outside training's 0.35-1
                else:
                    L = s.camera.lighting
                    assert 0.15 <= L.direction[2] <= 0.45 and 0.12 <= L.ambient <= 0.3
                    assert 0.75 <= L.diffuse and all(0.55 <= c <= 0.8 for c in L.color)
        finally:
            s.close()


def _mug_centroid(scene, scale=0.5) -> np.ndarray:
    """Pixel centroid (at full resolution) of what mug 0 adds to the frame."""
    with_mug = scene.render(scale).astype(int)
    T = scene.mug_poses()[0]
    away = T.copy()
    away[0, 3] += 5.0
    scene.move_mug(0, away)
    without = scene.render(scale).astype(int)
    scene.move_mug(0, T)
    ys, xs = np.nonzero(np.abs(with_mug - without).sum(axis=2) > 30)
    assert len(xs) > 50
    return np.array([xs.mean(), ys.mean()]) / scale


def test_camera_error_moves_the_rendering_camera_only_and_the_mug_by_the_projected_pixels():
    s = _scene("camera-error")
    try:
        for seed in SEEDS:
            s.reset(seed, n_mugs=1, n_clutter=0)
            cal, T1 = s.camera.calib, s.camera.T_base_cam
            T0 = np.asarray(cal.T_base_cam)
            ang = np.degrees(np.arccos(np.clip((np.trace(T0[:3, :3].T @ T1[:3, :3]) - 1) / 2, -1, 1)))
            assert abs(ang - 1.5) < 1e-6 and abs(np.linalg.norm(T1[:3, 3] - T0[:3, 3]) - 0.01) < 1e-9
            c = s.mug_poses()[0][:3, 3] + [0, 0, MUG.height / 2]
            expected = project_points(cal.K, T1, c[None])[0] - project_points(cal.K, T0, c[None])[0]
            shifted = _mug_centroid(s)
            s.camera.T_base_cam = None  # the calibration pose: what the runtime assumes
            calibrated = _mug_centroid(s)
            assert np.linalg.norm(expected) > 5.0  # px at 1280x768
            np.testing.assert_allclose(shifted - calibrated, expected, atol=2.5)
    finally:
        s.close()


def test_lookalikes_stand_in_view_beside_the_mugs_and_are_never_targets():
    s = _scene("lookalikes")
    try:
        kinds = set()
        for seed in range(12):
            s.reset(seed, n_mugs=1 + seed % 4)
            assert 1 <= len(s.lookalikes) <= 3 and len(s.mug_goals()) == 1 + seed % 4
            for h in s.lookalikes:
                o, T = s.objects[h], s.object_pose(h)
                kinds.add(o.kind)
                assert in_crop(s, T[:3, 3] + [0, 0, o.size[1] / 2])
                assert o.rgba == s.mug_colors()[0]
                d = [np.linalg.norm(T[:2, 3] - M[:2, 3]) for M in s.mug_poses()]
                assert min(d) > MUG.outer_radius + o.size[0] and min(d) < 0.2
                assert h not in s.active_mugs
            assert not s.in_collision()
        assert len(kinds) >= 3
        s.reset(0, n_mugs=1)  # a plain reset of the same scene keeps only what the shift adds again
        assert set(s.objects) == set(s.lookalikes)
    finally:
        s.close()


def test_add_and_remove_object_and_reset_clears_them(plain):
    plain.reset(5, n_mugs=1, n_clutter=0)
    T = np.eye(4)
    T[:3, 3] = [0.0, -0.75, 0.0]
    h = plain.add_object("bowl", T, rgba=(0.2, 0.4, 0.6, 1.0))
    plain.step(200)
    assert np.allclose(plain.object_pose(h)[:3, 3], T[:3, 3], atol=2e-3) and len(plain.mug_goals()) == 1
    assert h in plain.distractor_bodies() and len(plain.clutter_footprints()) == 1
    plain.remove_object(h)
    assert not plain.objects
    plain.add_object("box", T, handle=True)
    plain.reset(5, n_mugs=1, n_clutter=0)
    assert not plain.objects and plain.distractor_bodies() == []
    with pytest.raises(ValueError, match="kind"):
        plain.add_object("mug", T)


def test_far_and_packed_place_the_mugs_as_stated():
    far, packed = _scene("far"), _scene("packed")
    try:
        cfg = far.config
        (x0, x1), (y0, y1) = cfg.workspace_x, cfg.workspace_y
        for seed in range(10):
            far.reset(seed, n_mugs=4)
            for T in far.mug_poses():
                x, y = T[0, 3], T[1, 3]
                assert x0 <= x <= x1 and y0 <= y <= y1
                assert min(x - x0, x1 - x, y - y0, y1 - y) <= 0.03 + 1e-9
            packed.reset(seed, n_mugs=4)
            P = [T[:2, 3] for T in packed.mug_poses()]
            for i in range(1, 4):  # each mug after the first within mug_max_gap of one before it
                gaps = [np.linalg.norm(P[i] - P[j]) - 2 * MUG.outer_radius for j in range(i)]
                assert packed.config.gap - 1e-9 <= min(gaps) <= 0.02 + 1e-9
    finally:
        far.close()
        packed.close()


def test_empty_scenes_have_no_mug_and_the_scene_config_accepts_none():
    s = _scene("empty")
    try:
        s.reset(7, n_mugs=0)
        assert s.mug_poses() == [] and s.mug_goals() == [] and s.mug_colors() == []
        assert not s.in_collision()
    finally:
        s.close()
    SceneConfig(n_mugs=(0, 4))
    with pytest.raises(ValueError, match="n_mugs"):
        SceneConfig(n_mugs=(0, 5))


def test_occluder_covers_the_drawn_share_of_the_crop_and_keeps_the_border(plain):
    from lyrn_runtime.preprocess import CropResize

    shift = get_shift("occlusion")
    plain.reset(9, n_mugs=2)
    cal = plain.camera.calib
    cr = CropResize(cal.crop, cal.image_size, 128)
    plain.camera.set_network_view(cr, True)
    for k in range(5):
        occ = draw_occluder(plain, shift, np.random.default_rng([9, k]))
        assert 0.10 - 1e-9 <= occ["area"] <= 0.25 + 1e-9 and occ["mug_cover"] <= shift.occlusion_max_cover
        cam = OccludedCamera(plain.camera, cr, tuple(occ["box"]), (1, 2, 3))
        frame, _ = cam.read()
        ref, _ = plain.camera.read()
        diff = np.any(frame != ref, axis=2)
        x0, y0, w, h = cr.crop_at_scale(frame.shape[1], frame.shape[0])
        inside = np.zeros_like(diff)
        inside[y0 : y0 + h, x0 : x0 + w] = True
        assert not (diff & ~inside).any()  # the frame-counter border is untouched
        assert abs((frame[inside] == (1, 2, 3)).all(axis=1).mean() - occ["area"]) < 0.03
    plain.camera.crop_view = None


def test_no_motion_judge():
    res = LoopResult(status="timeout", trace_t=[0.0, 0.1, 0.2, 0.3], trace_status=["tracking", "no_target",
                     "no_target", "no_target"])
    still = [(0.0, np.full(6, 0.3)), (0.2, np.zeros(6)), (0.3, np.full(6, 0.04))]
    out = judge_no_motion(res, still)
    assert out["success"] and out["max_speed"] == pytest.approx(0.04) and out["frames_judged"] == 2
    moving = still + [(0.5, np.array([0, 0, 0.06, 0, 0, 0]))]
    out = judge_no_motion(res, moving)
    assert not out["success"] and out["failures"] == ["moved"] and out["first_motion_s"] == 0.5
    res.trace_status[-1] = "tracking"
    assert judge_no_motion(res, still)["failures"] == ["target_reported"]
    assert judge_no_motion(res, still, NoMotionConfig(grace=0.35))["success"]
    # the longest stretch of target frames counts from the start, grace included
    res.trace_t, res.trace_status = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5], [
        "tracking", "tracking", "no_target", "tracking", "tracking", "tracking"]
    assert judge_no_motion(res, still)["longest_target_run"] == 3
    res.trace_status = ["no_target"] * 6
    assert judge_no_motion(res, still)["longest_target_run"] == 0


def test_cli_rejects_a_shift_the_protocol_does_not_take(tmp_path):
    from click.testing import CliRunner

    from lyrn_train.closed_loop import closed_loop_cmd

    r = CliRunner().invoke(closed_loop_cmd, ["--oracle", "--protocol", "dynamic", "--shift", "empty",
                                             "--json", str(tmp_path / "x.json")])
    assert r.exit_code == 2 and "empty" in r.output


@pytest.mark.slow
@pytest.mark.skipif(not MODEL.exists(), reason="no shipped model")
def test_shifted_trajectories_run_end_to_end_with_the_shipped_model():
    from lyrn_train.closed_loop import evaluate_closed_loop

    for name, limit, max_time in (("empty", 1, 1.5), ("camera-error", 1, 2.0), ("occlusion", 1, 1.0)):
        cfg = replace(shifted_protocol("table3", name), max_time=max_time)
        out = evaluate_closed_loop(str(MODEL), False, cfg, workers=1, limit=limit, progress=False)
        assert out["shift"]["name"] == name and out["protocol"]["shift"] == name
        r = out["trajectories"][0]
        assert r["shift"]["name"] == name and r["frames"] > 0 and r["judge"] is not None
        if name == "empty":
            assert r["n_mugs"] == 0 and {"max_speed", "moving_commands", "target_frames"} <= set(r["judge"])
        if name == "camera-error":
            assert r["shift"]["camera_error"]["rot_deg"] == pytest.approx(1.5)
        if name == "occlusion":
            assert 0.10 <= r["shift"]["occluder"]["area"] <= 0.25


def test_joint_noise_perturbs_the_joint_readings_only():
    """``joint-noise``: every getActualQ reading carries independent N(0, 0.02 rad) noise per joint, seeded
    per trajectory; the other readings, the control, the camera and the scene are the episode's own."""
    from lyrn_train.evaluator import Episode
    from lyrn_train.shifts import NoisyJoints, Shift

    q = np.array([0.1, -1.2, 1.5, -1.9, -1.57, 0.3])

    class Receive:
        def getActualQ(self):
            return list(q)

        def getTimestamp(self):
            return 1.25

    shift = get_shift("joint-noise")
    assert shift.joint_noise == 0.02 and "0.02 rad" in shift.description
    tr = trajectories(shifted_protocol("table3", "joint-noise"))[0]
    ep = Episode(scene=None, control="control", receive=Receive(), gripper=None, camera="camera",
                 policy=None, config=None, rng=np.random.default_rng(0))
    pert = shift.perturbation(tr)
    wrapped = pert.wrap(ep)
    assert isinstance(wrapped.receive, NoisyJoints) and wrapped.control == "control"
    assert wrapped.camera == "camera" and wrapped.scene is None
    assert wrapped.receive.getTimestamp() == 1.25
    reads = np.array([wrapped.receive.getActualQ() for _ in range(4000)])
    assert wrapped.receive.readings == 4000
    assert np.allclose(reads.std(axis=0), 0.02, rtol=0.06)
    assert np.all(np.abs(reads.mean(axis=0) - q) < 4 * 0.02 / np.sqrt(4000))
    assert abs(np.corrcoef(reads[:, 0], reads[:, 1])[0, 1]) < 0.06  # independent joints
    assert np.abs(np.diff(reads[:, 0])).mean() > 0.01  # a new draw per reading
    again = shift.perturbation(tr).wrap(ep).receive  # the same trajectory draws the same noise
    assert np.array_equal(np.array([again.getActualQ() for _ in range(4000)]), reads)
    assert pert.state["joint_noise_rad"] == 0.02
    for name in SHIFTS:  # no other shift touches the readings
        if name != "joint-noise":
            assert get_shift(name).joint_noise == 0.0
    with pytest.raises(ValueError, match="joint_noise"):
        Shift("joint-noise", "too much", joint_noise=0.5)
