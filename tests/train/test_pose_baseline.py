"""The pose baseline end to end on a tiny scale: pose labels from the generator, the per-cell targets and
their warp, training, export with metadata and parity, the PBVS policy's step contract, ``lyrn evaluate
pose`` and a two-trajectory closed-loop run picked from the model's metadata."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from lyrn_runtime.pose_decode import block_mean, detect
from lyrn_runtime.pose_points import control_points_input
from lyrn_train.augment import random_affine
from lyrn_train.pose_targets import CENTROID, PoseTargetConfig, pose_targets, warp_keypoints


def test_targets_centre_on_the_centroid_cell_and_regress_its_block():
    kp = np.full((1, 2, 9, 2), np.nan, np.float32)
    kp[0, 0] = np.array([[20.0 + i, 30.0 - i] for i in range(9)])
    kp[0, 0, CENTROID] = [21.0, 37.0]  # cell (row 4, col 2) of an 8 px grid
    conf, off, mask = pose_targets(kp, 64, 8, PoseTargetConfig(sigma=0.8, radius=1))
    assert np.unravel_index(conf[0].argmax(), conf[0].shape) == (4, 2)
    assert mask[0].sum() == 9 and mask[0, 3:6, 1:4].all()
    # offsets in cells from each cell's centre give back the points
    r, c = 3, 1
    back = off[0, r, c] * 8.0 + np.array([(c + 0.5) * 8.0, (r + 0.5) * 8.0])
    np.testing.assert_allclose(back, kp[0, 0], atol=1e-4)
    assert np.all(conf >= 0) and np.all(conf <= 1)


def test_nearer_centroid_wins_a_shared_cell():
    kp = np.full((1, 2, 9, 2), 0.0, np.float32)
    kp[0, 0, :] = [20.0, 20.0]
    kp[0, 1, :] = [30.0, 20.0]  # one cell to the right: the blocks overlap
    _, off, mask = pose_targets(kp, 64, 8)
    cell = off[0, 2, 3] * 8.0 + np.array([3.5 * 8.0, 2.5 * 8.0])  # cell (2, 3): centre x 28, nearer mug 1
    np.testing.assert_allclose(cell[CENTROID], [30.0, 20.0], atol=1e-4)
    assert mask[0].sum() == 12


def test_keypoints_follow_the_image_warp():
    """A bright pixel warped by cv2 lands where ``warp_keypoints`` puts its (pixel-centre) coordinates."""
    import cv2

    rng = np.random.default_rng(3)
    img = np.zeros((64, 64), np.float32)
    img[20, 41] = 1.0  # pixel (x 41, y 20): centre (41.5, 20.5) in the [i, i+1) convention
    A = random_affine(rng, 64, scale=(0.9, 1.1), max_deg=10.0)
    w = cv2.warpAffine(img, A, (64, 64), flags=cv2.INTER_LINEAR)
    ys, xs = np.mgrid[0:64, 0:64]
    centre = np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum() + 0.5
    kp = np.full((1, 1, 9, 2), [41.5, 20.5], np.float32)
    np.testing.assert_allclose(warp_keypoints(kp, A[None])[0, 0, 0], centre, atol=0.05)
    assert np.isnan(warp_keypoints(np.full((1, 1, 9, 2), np.nan), A[None])).all()


def test_detect_finds_peaks_and_averages_their_block():
    conf = np.zeros((8, 8), np.float32)
    conf[2, 2], conf[2, 3], conf[6, 5] = 0.9, 0.6, 0.8
    kp = np.zeros((8, 8, 9, 2), np.float32)
    kp[2, 2], kp[2, 3], kp[6, 5] = 10.0, 20.0, 50.0
    dets = detect(conf, kp, 0.5)
    assert [d.cell for d in dets] == [(2, 2), (6, 5)]
    w = np.array([0.9, 0.6]) + 1e-9
    np.testing.assert_allclose(dets[0].keypoints, (10 * w[0] + 20 * w[1]) / w.sum(), rtol=1e-6)
    np.testing.assert_allclose(block_mean(conf, kp, 6, 5), 50.0, rtol=1e-5)
    assert detect(np.full((8, 8), np.nan), kp) == []


@pytest.fixture(scope="module")
def pose_run(tmp_path_factory):
    """A tiny pose dataset from the generator, a 1-epoch tiny model and its ONNX file."""
    from lyrn_runtime.cli import main

    root = tmp_path_factory.mktemp("pose")
    runner = CliRunner()
    data = root / "data"
    r = runner.invoke(
        main,
        [
            "datagen",
            "--preset",
            "tiny",
            "--scenes",
            "10",
            "--samples-per-scene",
            "2",
            "--mugs",
            "1",
            "--pose-labels",
            "--out",
            str(data),
        ],
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(
        main,
        [
            "pose",
            "train",
            str(data),
            "--out",
            str(root / "run"),
            "--preset",
            "tiny",
            "--epochs",
            "1",
            "--batch-size",
            "8",
            "--threads",
            "1",
        ],
    )
    assert r.exit_code == 0, r.output
    onnx = root / "pose.onnx"
    r = runner.invoke(main, ["pose", "export", str(root / "run" / "best.pt"), "-o", str(onnx)])
    assert r.exit_code == 0, r.output
    return {"root": root, "data": data, "onnx": onnx}


def test_generator_writes_pose_labels_consistent_with_the_projection(pose_run):
    from lyrn_runtime.calibration_file import from_dict
    from lyrn_train.dataset_format import read_manifest

    m = read_manifest(pose_run["data"])
    assert m["config"]["pose_labels"] is True and m["K_max"] == 1
    calib = from_dict(m["calibration"])
    from lyrn_runtime.preprocess import CropResize

    cr = CropResize(tuple(m["crop"]), tuple(m["full_size"]), m["input_size"])
    with np.load(pose_run["data"] / "shard-00000.npz") as z:
        kp, T, T_cam = z["keypoints"], z["T_base_mug"], z["T_base_cam"]
    assert kp.shape[1:] == (1, 9, 2) and T.shape[1:] == (1, 4, 4) and T_cam.shape[1:] == (4, 4)
    # the labels are the control points through the rendering camera, which is near the calibration's
    again = control_points_input(calib.K, T_cam[0].astype(float), T[0, 0].astype(float), cr)
    np.testing.assert_allclose(kp[0, 0], again, atol=1e-3)
    assert np.linalg.norm(T_cam[0, :3, 3] - calib.T_base_cam[:3, 3]) < 0.05


def test_export_carries_the_pose_metadata_and_loads_as_pbvs(pose_run):
    from lyrn_runtime.calibration_file import load as default_calibration
    from lyrn_runtime.model_meta import read_props
    from lyrn_runtime.pbvs_policy import PbvsPolicy
    from lyrn_runtime.policy import PolicyLoadError
    from lyrn_runtime.pose_model import model_kind

    props = read_props(pose_run["onnx"].read_bytes())
    assert props["lyrn.kind"] == "pose" and model_kind(pose_run["onnx"]) == "pose"
    assert float(props["lyrn.pose.conf_threshold"]) == 0.5
    assert json.loads(props["lyrn.pose.mug"])["height"] == pytest.approx(0.1)
    calib = default_calibration()
    pol = PbvsPolicy.load(pose_run["onnx"], calib=calib, threads=1)
    conf, kp = pol.infer(np.zeros((64, 64, 3), np.uint8))
    assert conf.shape == (8, 8) and kp.shape == (8, 8, 9, 2)
    with pytest.raises(PolicyLoadError, match="calibration"):
        PbvsPolicy.load(pose_run["onnx"], calib=None, threads=1)
    bad = pose_run["root"] / "bad.onnx"
    bad.write_bytes(pose_run["onnx"].read_bytes()[:-100])
    with pytest.raises(PolicyLoadError):
        PbvsPolicy.load(bad, calib=calib, threads=1)


def test_pbvs_step_contract_on_bad_input(pose_run):
    from lyrn_runtime.calibration_file import load as default_calibration
    from lyrn_runtime.pbvs_policy import PbvsPolicy
    from lyrn_runtime.policy import Status

    pol = PbvsPolicy.load(pose_run["onnx"], calib=default_calibration(), threads=1)
    q = np.array([0.0, -1.2, 1.2, -1.5, -1.57, 0.0])
    frame = np.full((768, 1280, 3), 90, np.uint8)
    cmd = pol.step(frame, q)
    assert cmd.status == Status.NO_TARGET and "blank frame" in cmd.reason and not np.any(cmd.qd)
    frame = np.random.default_rng(0).integers(0, 256, (768, 1280, 3), dtype=np.uint8)
    cmd = pol.step(frame, q)
    assert cmd.status in (Status.TRACKING, Status.NO_TARGET) and np.all(np.isfinite(cmd.qd))
    for bad_frame, bad_q in ((None, q), (frame, np.full(6, np.nan)), (frame[:10], q)):
        cmd = pol.step(bad_frame, bad_q)
        assert cmd.status == Status.STOPPED and not np.any(cmd.qd) and cmd.reason


def test_pbvs_follows_the_min_v_pose_through_the_control_state(pose_run, monkeypatch):
    """With the estimates given, PBVS commands the cLf control of the smallest-V goal, clamped."""
    from lyrn_runtime.calibration_file import load as default_calibration
    from lyrn_runtime.lyapunov import clf_control
    from lyrn_runtime.objects import mug_goal
    from lyrn_runtime.pbvs_policy import PbvsPolicy
    from lyrn_runtime.pose_decode import Detection

    pol = PbvsPolicy.load(pose_run["onnx"], calib=default_calibration(), threads=1)
    q = np.array([0.0, -1.2, 1.2, -1.5, -1.57, 0.0])
    near, far = np.eye(4), np.eye(4)
    near[:3, 3], far[:3, 3] = [0.0, -0.45, 0.0], [0.15, -0.6, 0.0]
    dets = [(Detection(0.9, (1, 1), np.zeros((9, 2))), far), (Detection(0.8, (5, 5), np.zeros((9, 2))), near)]
    monkeypatch.setattr(pol, "poses", lambda conf, kp: dets)
    cmd = pol.step(np.random.default_rng(0).integers(0, 256, (768, 1280, 3), dtype=np.uint8), q)
    Vs = [clf_control(q, mug_goal(T), tcp=pol.T_flange_tcp)[0] for _, T in dets]
    assert cmd.chosen == int(np.argmin(Vs)) and cmd.clf == pytest.approx(min(Vs))
    assert cmd.cells.tolist() == [[1, 1], [5, 5]]
    assert np.all(np.abs(cmd.qd) <= pol.control.qd_max + 1e-12)


def test_evaluate_pose_and_a_two_trajectory_pbvs_run(pose_run, tmp_path):
    from lyrn_runtime.cli import main
    from lyrn_train.closed_loop import evaluate_closed_loop
    from lyrn_train.protocols import PROTOCOLS

    out = tmp_path / "pose.json"
    r = CliRunner().invoke(
        main,
        [
            "evaluate",
            "pose",
            "--model",
            str(pose_run["onnx"]),
            "--data",
            str(pose_run["data"]),
            "--limit",
            "2",
            "--json",
            str(out),
        ],
    )
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    assert res["add_s"]["samples"] == 2 and 0.0 <= res["add_s"]["accuracy_percent"] <= 100.0
    assert res["table2"]["overall"]["frames"] == 2
    cl = evaluate_closed_loop(
        str(pose_run["onnx"]), False, PROTOCOLS["table3"], workers=1, limit=2, progress=False
    )
    assert len(cl["trajectories"]) == 2
    assert all(t["status"] in ("converged", "timeout", "stopped", "no_target") for t in cl["trajectories"])


def test_lyrn_run_sim_and_bench_take_a_pose_model(pose_run, tmp_path):
    from lyrn_runtime.cli import main

    out = tmp_path / "run.json"
    r = CliRunner().invoke(
        main,
        [
            "run",
            "--sim",
            "--model",
            str(pose_run["onnx"]),
            "--max-time",
            "0.5",
            "--threads",
            "1",
            "--json",
            str(out),
        ],
    )
    assert r.exit_code == 0, r.output
    assert json.loads(out.read_text())["status"] in ("timeout", "converged", "no_target")
    r = CliRunner().invoke(
        main, ["bench", "--model", str(pose_run["onnx"]), "--frames", "20", "--threads", "1"]
    )
    assert r.exit_code == 0, r.output
    assert "end_to_end" in r.output


def test_errors_name_the_problem(pose_run, tmp_path):
    from lyrn_runtime.cli import main
    from lyrn_train.export import random_model_onnx

    lyrn = tmp_path / "lyrn.onnx"
    random_model_onnx("tiny", out=lyrn)
    runner = CliRunner()
    r = runner.invoke(
        main, ["evaluate", "pose", "--model", str(lyrn), "--no-table2", "--data", str(pose_run["data"])]
    )
    assert r.exit_code != 0 and "not a pose model" in r.output
    r = runner.invoke(main, ["pose", "export", str(lyrn), "-o", str(tmp_path / "x.onnx")])
    assert r.exit_code != 0 and "cannot read pose checkpoint" in r.output
    assert isinstance(r.exception, SystemExit)  # a one-line error, not an exception out of the command
    plain = tmp_path / "plain"
    r = runner.invoke(
        main,
        ["datagen", "--preset", "tiny", "--scenes", "10", "--samples-per-scene", "1", "--out", str(plain)],
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(main, ["pose", "train", str(plain), "--out", str(tmp_path / "run"), "--preset", "tiny"])
    assert r.exit_code != 0 and "no pose labels" in r.output
    r = runner.invoke(main, ["datagen", "--mugs", "x-2", "--scenes", "10", "--out", str(tmp_path / "d")])
    assert r.exit_code != 0 and "--mugs" in r.output


def test_resume_continues_and_refuses_another_config(pose_run, tmp_path):
    from dataclasses import replace

    from lyrn_train.checkpoints import CheckpointError
    from lyrn_train.pose_train import PoseTrainConfig, train

    cfg = PoseTrainConfig(data=(str(pose_run["data"]),), preset="tiny", epochs=1, batch_size=8, threads=1)
    out = tmp_path / "run"
    train(cfg, out)
    train(replace(cfg, epochs=2), out, resume=True)
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [0, 1]
    with pytest.raises(CheckpointError, match="lr"):
        train(replace(cfg, epochs=3, lr=1e-2), out, resume=True)
    train(cfg, out)  # a fresh run into the folder starts its log again
    assert [json.loads(x)["epoch"] for x in (out / "log.jsonl").read_text().splitlines()] == [0]


def test_bad_network_output_or_metadata_stops_or_refuses(pose_run, monkeypatch):
    from lyrn_runtime.calibration_file import load as default_calibration
    from lyrn_runtime.model_meta import PolicyLoadError
    from lyrn_runtime.pbvs_policy import PbvsPolicy
    from lyrn_runtime.policy import Status

    pol = PbvsPolicy.load(pose_run["onnx"], calib=default_calibration(), threads=1)
    q = np.array([0.0, -1.2, 1.2, -1.5, -1.57, 0.0])
    frame = np.random.default_rng(0).integers(0, 256, (768, 1280, 3), dtype=np.uint8)  # not blank
    S = pol.meta.grid
    for conf, kp in (
        (np.full((S, S), np.nan), np.zeros((S, S, 9, 2))),
        (np.zeros((S, 2)), np.zeros((S, 2, 9, 2))),
    ):
        monkeypatch.setattr(pol, "infer", lambda rgb, conf=conf, kp=kp: (conf, kp))
        cmd = pol.step(frame, q)
        assert cmd.status == Status.STOPPED and not np.any(cmd.qd) and "network output" in cmd.reason
    meta = pol.meta
    for key, bad in (("lyrn.pose.conf_threshold", "nan"), ("lyrn.pose.mug", "{not json"), ("lyrn.clf", "[]")):
        broken = type(meta)(**{**meta.__dict__, "extra": {**meta.extra, key: bad}})
        with pytest.raises(PolicyLoadError, match=key):
            PbvsPolicy(broken, default_calibration())
    with pytest.raises(TypeError):
        pol.postprocess(None, None, None)
