"""Closed-loop data aggregation: a policy's visited states become a regular, correctly labelled dataset."""


import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("onnxruntime")

from lyrn_runtime.lyapunov import clf_control, jtqj  # noqa: E402
from lyrn_train.dagger import DaggerConfig, DaggerSampler, collect, file_sha256  # noqa: E402
from lyrn_train.dataset import LyrnDataset  # noqa: E402
from lyrn_train.sampling import PURPOSE_DAGGER, PURPOSE_EVAL, PURPOSE_TRAIN, scene_seed  # noqa: E402


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from lyrn_train.export import random_model_onnx

    path = tmp_path_factory.mktemp("dagger") / "tiny.onnx"
    random_model_onnx("tiny", path)
    return path


def _cfg(model, **kw):
    base = dict(model=str(model), preset="tiny", model_sha256=file_sha256(model), scenes=2,
                starts_per_scene=1, max_time=0.3, record_every=5, min_dq=0.0, scenes_per_shard=1, val_every=2)
    return DaggerConfig(**{**base, **kw})


def test_dagger_seeds_are_their_own_stream():
    dag = {scene_seed(b, i, PURPOSE_DAGGER) for b in range(3) for i in range(5000)}
    other = {scene_seed(b, i, p) for p in (PURPOSE_TRAIN, PURPOSE_EVAL) for b in range(3)
             for i in range(5000)}
    assert not dag & other


def test_collected_states_carry_exact_labels_and_load_as_a_dataset(tiny_model, tmp_path):
    cfg = _cfg(tiny_model)
    m = collect(cfg, tmp_path / "d", workers=1, progress=False)
    assert m["complete"] and m["counts"]["samples"] == sum(s["n"] for s in m["shards"]) >= 2 * 3
    assert m["dagger"]["model_sha256"] == cfg.model_sha256 and m["input_size"] == 64 and m["grid"] == 8
    z = np.load(tmp_path / "d" / "shard-00000.npz")
    n = z["q"].shape[0]
    assert n == 4  # frames 0, 5 and 10 of 15, and the last frame (14), which closes the trajectory
    # labels are the exact cLf of every instance at the recorded q
    k_n = int(z["n_instances"][0])
    for i in range(n):
        q = z["q"][i].astype(float)
        for k in range(k_n):
            V, u = clf_control(q, z["T_base_goal"][i, k].astype(float))
            assert z["V"][i, k] == pytest.approx(V, rel=1e-4, abs=1e-7)
            np.testing.assert_allclose(z["u"][i, k], u, rtol=1e-4, atol=1e-6)
        assert np.isnan(z["V"][i, k_n:]).all()
        np.testing.assert_allclose(z["JtQJ"][i], jtqj(q), rtol=1e-4, atol=1e-6)
    assert z["image"].shape == (n, 64, 64, 3) and z["image"].dtype == np.uint8 and z["image"].std() > 1
    assert (z["ioc"] > 0.6).any() and 0 <= int(z["followed"][0]) < k_n
    # a regular dataset: scene 1 of 2 is validation (val_every=2)
    assert len(LyrnDataset(tmp_path / "d", "train")) == n and len(LyrnDataset(tmp_path / "d", "val")) >= 1
    # resume is a no-op; another model (digest) is refused
    assert collect(cfg, tmp_path / "d", workers=1, progress=False)["counts"] == m["counts"]
    import click

    with pytest.raises(click.ClickException, match="another config"):
        collect(_cfg(tiny_model, model_sha256="0" * 64), tmp_path / "d", workers=1, progress=False)


class _ConstantPolicy:
    """A policy stub commanding a constant joint velocity."""

    def __init__(self, meta, qd):
        self.meta, self.qd = meta, np.asarray(qd, float)

    def reset(self):
        pass

    def step(self, frame, q, dt):
        from lyrn_runtime.policy import Command

        assert frame.ndim == 3 and frame.dtype == np.uint8
        moving = bool(np.any(self.qd))
        status = "tracking" if moving else "no_target"
        return Command(qd=self.qd.copy(), clf=0.1 if moving else None, status=status)


def _run_stub(model, qd, **kw):
    from lyrn_runtime.policy import Policy

    cfg = _cfg(model, scenes=1, **kw)
    s = DaggerSampler(cfg, policy=_ConstantPolicy(Policy.load(model, threads=1).meta, qd))
    try:
        return s.scene_samples(0), s.stats
    finally:
        s.scene.close()


def test_command_is_integrated_kinematically(tiny_model):
    qd = np.array([0.05, 0.0, 0.0, 0.0, 0.0, -0.05])
    out, stats = _run_stub(tiny_model, qd, max_time=0.4, record_every=5)
    assert len(out) == 5 and stats["frames"] == 20  # frames 0, 5, 10, 15 and the last (19)
    steps = np.array([5, 5, 5, 4]) * 0.02  # s between records
    np.testing.assert_allclose(np.diff([o["q"] for o in out], axis=0), steps[:, None] * qd, atol=1e-6)


def test_still_arm_is_recorded_once_plus_its_last_state(tiny_model):
    """min_dq: a policy whose command is zero produces the first and the last state only."""
    out, stats = _run_stub(tiny_model, np.zeros(6), max_time=0.4, record_every=2, min_dq=1e-3)
    assert len(out) == 2 and stats["ends"] == {"no_target": 1}
    np.testing.assert_array_equal(out[0]["q"], out[1]["q"])


def test_bad_config_and_corrupt_model_give_clear_errors(tmp_path):
    from click.testing import CliRunner

    from lyrn_train.dagger import dagger_cmd

    with pytest.raises(ValueError, match="record_every >= 1"):
        DaggerConfig(model="m.onnx", preset="edge", record_every=0)
    with pytest.raises(ValueError, match="unknown preset"):
        DaggerConfig(model="m.onnx", preset="huge")
    for dt, max_time in ((0.15, 10.0), (0.02, 4000.0), (0.02, 0.01)):  # outside the closed loop's bounds
        with pytest.raises(ValueError, match="dt <= 0.1 s"):
            DaggerConfig(model="m.onnx", preset="edge", dt=dt, max_time=max_time)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    r = CliRunner().invoke(dagger_cmd, ["--model", str(bad), "--out", str(tmp_path / "d")])
    assert r.exit_code == 1 and "cannot load" in r.output and not (tmp_path / "d").exists()


def test_cli_mug_range_and_move_probability_are_validated(tiny_model, tmp_path):
    from click.testing import CliRunner

    from lyrn_train.dagger import dagger_cmd

    for extra, msg in ((["--mugs", "0", "2"], "mugs must be"), (["--move-prob", "2"], "move_prob")):
        r = CliRunner().invoke(dagger_cmd, ["--model", str(tiny_model), "--out", str(tmp_path / "d"), *extra])
        assert r.exit_code == 2 and msg in r.output and not (tmp_path / "d").exists()


class _AllCellsPolicy(_ConstantPolicy):
    """A stub whose chosen cluster is every cell of the grid: it follows the mug owning most cells."""

    def step(self, frame, q, dt):
        from lyrn_runtime.policy import Command

        S = self.meta.grid
        cells = np.stack(np.meshgrid(np.arange(S), np.arange(S), indexing="ij"), -1).reshape(-1, 2)
        return Command(qd=self.qd.copy(), clf=0.1, status="tracking", chosen=0, cells=cells,
                       labels=np.zeros(len(cells), np.int64))


def test_move_relabels_the_moved_mug_and_restores_the_scene(tiny_model):
    """move_prob = 1: the followed mug is moved 10-20 cm at move_time; the states after the move carry
    the new goal and IoC map, and the next start of the scene sees the mug back in place."""
    from lyrn_runtime.policy import Policy

    cfg = _cfg(tiny_model, scenes=1, starts_per_scene=2, mugs=(1, 1), max_time=0.4, record_every=5,
               move_prob=1.0, move_time=(0.15, 0.15))
    assert cfg.digest() != _cfg(tiny_model, scenes=1, starts_per_scene=2, mugs=(1, 1), max_time=0.4,
                                record_every=5).digest()
    s = DaggerSampler(cfg, policy=_AllCellsPolicy(Policy.load(tiny_model, threads=1).meta, np.zeros(6)))
    try:
        out = s.scene_samples(0)
    finally:
        s.scene.close()
    assert s.stats["moves"] == 2 and len(out) == 2 * 5  # frames 0 5 10 15 19, twice (min_dq = 0)
    for traj in (out[:5], out[5:]):
        g = [o["T_base_goal"][0] for o in traj]
        np.testing.assert_array_equal(g[0], g[1])  # frames 0 and 5: before the move at 0.15 s (frame 8)
        d = np.hypot(*(g[2][:2, 3] - g[1][:2, 3]))
        assert 0.10 - 1e-6 <= d <= 0.20 + 1e-6  # the goal moved with the mug
        assert not np.array_equal(traj[1]["ioc"], traj[2]["ioc"])
    np.testing.assert_allclose(out[0]["T_base_goal"], out[5]["T_base_goal"], atol=1e-6)  # restored


def test_digest_without_moves_is_unchanged_by_the_move_fields(tiny_model):
    d = _cfg(tiny_model).to_dict()
    assert "move_prob" not in d and "move_time" not in d
    with pytest.raises(ValueError, match="move_prob"):
        _cfg(tiny_model, move_prob=1.5)


def test_digests_of_configs_without_scene_options_are_pinned():
    """Datasets collected before the scene options existed resume: their digests stay these literals."""
    kw = dict(model="m.onnx", model_sha256="0" * 64)
    assert DaggerConfig(preset="tiny", scenes=2, starts_per_scene=1, max_time=0.3, record_every=5, min_dq=0.0,
                        scenes_per_shard=1, val_every=2, **kw).digest() == "79d9c20217169214"
    assert DaggerConfig(preset="edge", move_prob=0.5, **kw).digest() == "2f6273dc1f9810ac"


def test_scene_options_enter_the_digest_only_when_set(tiny_model):
    base = _cfg(tiny_model)
    assert DaggerConfig.from_profile("default", **{k: getattr(base, k) for k in (
        "model", "preset", "model_sha256", "scenes", "starts_per_scene", "max_time", "record_every", "min_dq",
        "scenes_per_shard", "val_every")}).digest() == base.digest()
    assert _cfg(tiny_model, empty_fraction=0.5).digest() != base.digest()
    robust = DaggerConfig.from_profile("robust", model=str(tiny_model), preset="tiny")
    assert robust.profile == "robust" and robust.ioc_view == "render" and robust.empty_fraction == 0.1
    assert robust.scene.camera_perturb_pos == 0.02 and robust.lookalike_prob == 0.5
    for bad, msg in ((dict(empty_fraction=1.5), "empty_fraction"), (dict(ioc_view="x"), "ioc_view")):
        with pytest.raises(ValueError, match=msg):
            _cfg(tiny_model, **bad)
    with pytest.raises(ValueError, match="profile"):
        DaggerConfig.from_profile("huge", model=str(tiny_model), preset="tiny")


def test_empty_scenes_are_labelled_absent_and_the_policy_still_drives(tiny_model):
    """empty_fraction 1: no mug; every recorded state has IoC 0, no owner, no V/u target, followed -1,
    while the (stub) policy keeps moving the arm, the states a phantom target leads into."""
    from lyrn_runtime.policy import Policy

    cfg = _cfg(tiny_model, scenes=1, max_time=0.2, record_every=5, empty_fraction=1.0)
    qd = np.array([0.05, 0.0, 0.0, 0.0, 0.0, -0.05])
    s = DaggerSampler(cfg, policy=_AllCellsPolicy(Policy.load(tiny_model, threads=1).meta, qd))
    try:
        out = s.scene_samples(0)
        assert s.scene.mug_poses() == []
    finally:
        s.scene.close()
    assert len(out) == 3  # frames 0, 5 and the last (9)
    for o in out:
        assert o["n_instances"] == 0 and o["followed"] == -1 and float(o["ioc"].max()) == 0.0
        assert (o["owner"] == -1).all() and np.isnan(o["V"]).all() and np.isnan(o["u"]).all()
    assert not np.array_equal(out[0]["q"], out[-1]["q"])


def test_robust_scene_options_shape_the_scene_and_label_through_the_rendering_camera(tiny_model):
    """Look-alikes placed and recorded, the rendering camera moved (camera_error recorded), and the IoC
    map is that of the mugs' boxes through the camera the frame is rendered from (ioc_view render)."""
    from lyrn_runtime.policy import Policy
    from lyrn_runtime.preprocess import CropResize
    from lyrn_runtime.sim.distractors import LookalikeConfig
    from lyrn_runtime.sim.scene_config import SceneConfig
    from lyrn_train.labels import ioc_and_owner, mug_box_input

    cfg = _cfg(tiny_model, scenes=1, max_time=0.1, record_every=5, mugs=(2, 2), lookalike_prob=1.0,
               lookalikes=LookalikeConfig(count=(2, 2)), ioc_view="render",
               scene=SceneConfig(camera_perturb_pos=0.02, camera_perturb_rot=float(np.radians(2.0))))
    s = DaggerSampler(cfg, policy=_ConstantPolicy(Policy.load(tiny_model, threads=1).meta, np.zeros(6)))
    try:
        out = s.scene_samples(0)
        cam, calib = s.scene.camera, s.scene.camera.calib
        cr = CropResize(calib.crop, calib.image_size, 64)
        boxes = np.array([mug_box_input(calib.K, cam.T_base_cam, T, cr) for T in s.scene.mug_poses()])
        ioc_render, _ = ioc_and_owner(boxes, 64, 8)
        boxes_cal = np.array([mug_box_input(calib.K, calib.T_base_cam, T, cr) for T in s.scene.mug_poses()])
        ioc_calib, _ = ioc_and_owner(boxes_cal, 64, 8)
    finally:
        s.scene.close()
    o = out[0]
    assert o["n_instances"] == 2 and np.isfinite(o["lookalike_box"][:2]).all()
    assert np.isnan(o["lookalike_box"][2:]).all()
    rot_deg, shift_m = o["camera_error"]
    assert 0.0 < rot_deg <= 2.0 + 0.3 and 0.0 < shift_m <= 0.02 * np.sqrt(3) + 0.01
    np.testing.assert_allclose(o["ioc"], ioc_render, atol=1e-6)
    assert not np.allclose(ioc_render, ioc_calib)  # the camera's move shows in the labels


def test_cli_profile_and_overrides_reach_the_manifest(tiny_model, tmp_path):
    import json

    from click.testing import CliRunner

    from lyrn_train.dagger import dagger_cmd

    r = CliRunner().invoke(dagger_cmd, [
        "--model", str(tiny_model), "--out", str(tmp_path / "d"), "--scenes", "1", "--max-time", "0.1",
        "--profile", "robust", "--empty-fraction", "1", "--lookalike-prob", "0"])
    assert r.exit_code == 0, r.output
    c = json.loads((tmp_path / "d" / "manifest.json").read_text())["config"]
    assert c["profile"] == "robust" and c["empty_fraction"] == 1.0 and c["lookalike_prob"] == 0.0
    assert c["ioc_view"] == "render" and c["scene"]["noise_textures"] is True


def _reference_trajectory(s: DaggerSampler, q0, cr, move):
    """The collection loop written out by hand (the rule of the module doc): frame f at q_f, the move at
    the start of the first frame at or after its time after a frame that followed a mug, q_{f+1} = q_f +
    dt qd unless that collides; returns the recorded (q, goal of instance 0, ioc) and the end."""
    from lyrn_runtime.preprocess import preprocess
    from lyrn_train.evaluator import majority_owner
    from lyrn_train.protocols import free_spot

    cfg = s.cfg
    s.policy.reset()
    goals, ioc, owner = s._labels(cr)
    q, q_last, k, out = np.array(q0, float), None, None, []
    n = int(round(cfg.max_time / cfg.dt))
    for f in range(n):
        s.scene.set_q(q)
        if move is not None and not move.get("done") and f * cfg.dt >= move["t"] and k is not None:
            if free_spot(s.scene, k, move["rng"], cfg.move_distance) is not None:
                move["done"] = True
                goals, ioc, owner = s._labels(cr)
        frame = s.scene.camera.network_frame(cr, True)
        cmd = s.policy.step(frame, q, cfg.dt)
        q_next = q + cfg.dt * np.asarray(cmd.qd, float)
        final = f == n - 1 or cmd.status in ("converged", "stopped")
        collided = not final and s._collides(q_next)
        final = final or collided
        moved = q_last is None or float(np.max(np.abs(q - q_last))) >= cfg.min_dq
        k = majority_owner(cmd, owner)
        if final or (f % cfg.record_every == 0 and moved):
            out.append((q.copy(), goals[0].copy(), ioc.copy(), preprocess(frame, cr)))
            q_last = q.copy()
        if final:
            return out, "collision" if collided else (cmd.status if cmd.status != "tracking" else "timeout")
        q = q_next


class _ConvergeAtPolicy(_ConstantPolicy):
    """Follows every cell (the mug with most cells) at a constant command, converged at frame ``at``."""

    def __init__(self, meta, qd, at):
        super().__init__(meta, qd)
        self.at, self.n = at, 0

    def reset(self):
        self.n = 0

    def step(self, frame, q, dt):
        from lyrn_runtime.policy import Command

        S, self.n = self.meta.grid, self.n + 1
        cells = np.stack(np.meshgrid(np.arange(S), np.arange(S), indexing="ij"), -1).reshape(-1, 2)
        status = "converged" if self.n == self.at else "tracking"
        return Command(qd=self.qd.copy() if status == "tracking" else np.zeros(6), clf=0.1, status=status,
                       chosen=0, cells=cells, labels=np.zeros(len(cells), np.int64))


@pytest.mark.parametrize("at", [7, 8, 1000])  # converged on the frame before the move (frame 7), on it, never
def test_collection_equals_the_hand_written_loop(tiny_model, at):
    """Records (joint angles, goals, IoC maps and images) and the end match the rule written out by hand,
    with a move at 0.13 s: before it, on its frame and after it; a move due on the last frame never
    happens, so the last state keeps the labels its image shows."""
    from lyrn_runtime.policy import Policy
    from lyrn_runtime.preprocess import CropResize

    cfg = _cfg(tiny_model, scenes=1, mugs=(1, 1), max_time=0.4, record_every=3, move_prob=1.0,
               move_time=(0.13, 0.13))
    qd = np.array([0.2, -0.1, 0.1, 0.0, 0.3, -0.2])
    s = DaggerSampler(cfg, policy=_ConvergeAtPolicy(Policy.load(tiny_model, threads=1).meta, qd, at))
    try:
        seed = scene_seed(cfg.seed, 0, PURPOSE_DAGGER)
        rng = np.random.default_rng(seed)
        n_mugs = int(rng.integers(cfg.mugs[0], cfg.mugs[1] + 1))
        calib = s.scene.camera.calib
        cr = CropResize(calib.crop, calib.image_size, s.preset.input_size)
        from lyrn_train.scene_sampler import setup_scene

        sc = setup_scene(s.scene, cfg, seed, n_mugs, cr, s.preset)
        s._T_view = sc["T_view"]
        home = s.scene.mug_poses()
        from lyrn_runtime.kinematics import Q_HOME

        q0 = Q_HOME + np.array([0.0, 0.1, -0.1, 0.0, 0.0, 0.0])
        move_a = {"t": 0.13, "rng": np.random.default_rng(1)}
        got = s.trajectory(q0, index=0, n_mugs=sc["n_mugs"], cr=cr, move=move_a, record=None)
        for i, T in enumerate(home):
            s.scene.move_mug(i, T)
        move_b = {"t": 0.13, "rng": np.random.default_rng(1)}
        want, end = _reference_trajectory(s, q0, cr, move_b)
    finally:
        s.scene.close()
    assert len(got) == len(want) and s.stats["ends"] == {end: 1}
    assert bool(move_a.get("done")) == bool(move_b.get("done")) == (at > 7)
    for g, (q, goal, ioc, image) in zip(got, want, strict=True):
        np.testing.assert_allclose(g["q"], q, atol=1e-6)
        np.testing.assert_allclose(g["T_base_goal"][0], goal, atol=1e-6)
        np.testing.assert_array_equal(g["ioc"], ioc)
        np.testing.assert_array_equal(g["image"], image)


def test_cli_min_dq_reaches_the_config(tiny_model, tmp_path):
    """``lyrn dagger --min-dq`` sets DaggerConfig.min_dq (0: an arm at rest is recorded too)."""
    import json

    from click.testing import CliRunner

    from lyrn_runtime.cli import main

    args = ["dagger", "--model", str(tiny_model), "--scenes", "1", "--starts-per-scene", "1",
            "--max-time", "0.2", "--record-every", "2"]
    for extra, want in (([], DaggerConfig.min_dq), (["--min-dq", "0"], 0.0)):
        out = tmp_path / f"d{len(extra)}"
        r = CliRunner().invoke(main, [*args, *extra, "--out", str(out)])
        assert r.exit_code == 0, r.output
        assert json.loads((out / "manifest.json").read_text())["config"]["min_dq"] == want
    r = CliRunner().invoke(main, [*args, "--min-dq", "-1", "--out", str(tmp_path / "bad")])
    assert r.exit_code == 2 and "--min-dq" in r.output
