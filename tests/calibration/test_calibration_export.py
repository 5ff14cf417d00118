"""``lyrn calibrate export``: the calibration as OpenCV FileStorage YAML (read back with cv2.FileStorage)
and as a ROS camera_info YAML (parsed here by a small reader of its block-mapping subset)."""

import dataclasses
import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from calibration.cli import calibrate
from calibration.export import CameraInfoConfig, camera_info_yaml, export, opencv_yaml, ros_distortion
from lyrn_runtime import cli
from lyrn_runtime.calibration_file import load, save
from lyrn_runtime.se3 import rotvec_to_matrix


@pytest.fixture
def calib():
    c = load()
    K = c.K.copy()
    K[0, 2], K[1, 1] = 641.25, 1298.5
    return dataclasses.replace(c, K=K, dist=np.array([-0.21, 0.07, 1e-3, -4e-4, 0.013]),
                               provenance={"source": "test"})


def _scalar(text: str):
    text = text.strip()
    if text.startswith("[") and text.endswith("]"):
        return [float(v) for v in text[1:-1].split(",") if v.strip()]
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_block_yaml(text: str) -> dict:
    """The YAML subset camera_info files use: top-level ``key: scalar`` or ``key:`` followed by indented
    ``key: scalar`` lines; flow lists of numbers; ``#`` comment lines."""
    out: dict = {}
    current = None
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        key, _, value = line.strip().partition(":")
        if line.startswith(" "):
            assert current is not None, line
            out[current][key] = _scalar(value)
        elif value.strip():
            out[key], current = _scalar(value), None
        else:
            out[key], current = {}, key
    return out


def _matrix(d: dict) -> np.ndarray:
    return np.array(d["data"]).reshape(d["rows"], d["cols"])


def test_opencv_file_storage_round_trip(calib, tmp_path):
    p = tmp_path / "calib.yaml"
    export(calib, "opencv", p)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    assert int(fs.getNode("image_width").real()) == 1280 and int(fs.getNode("image_height").real()) == 768
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), calib.K, atol=1e-12)
    np.testing.assert_allclose(fs.getNode("distortion_coefficients").mat().ravel(), calib.dist, atol=1e-15)
    np.testing.assert_allclose(fs.getNode("T_base_cam").mat(), calib.T_base_cam, atol=1e-14)
    assert fs.getNode("table_height").real() == calib.table_height
    assert tuple(fs.getNode("crop").mat().ravel()) == calib.crop
    fs.release()
    assert p.stat().st_mode & 0o777 == 0o644 and not list(tmp_path.glob(".*tmp*"))


def test_camera_info_fields(calib):
    d = parse_block_yaml(camera_info_yaml(calib, CameraInfoConfig("wrist_cam")))
    assert d["image_width"] == 1280 and d["image_height"] == 768 and d["camera_name"] == "wrist_cam"
    assert d["distortion_model"] == "plumb_bob"
    np.testing.assert_array_equal(_matrix(d["camera_matrix"]), calib.K)
    np.testing.assert_array_equal(_matrix(d["distortion_coefficients"]), calib.dist[None])
    np.testing.assert_array_equal(_matrix(d["rectification_matrix"]), np.eye(3))
    np.testing.assert_array_equal(_matrix(d["projection_matrix"]), np.hstack([calib.K, np.zeros((3, 1))]))


def test_camera_info_comment_carries_T_base_cam(calib):
    line = next(ln for ln in camera_info_yaml(calib).splitlines() if "static_transform_publisher" in ln)
    words = line.split()
    v = {words[i][2:]: float(words[i + 1]) for i in range(len(words) - 1) if words[i] in
         ("--x", "--y", "--z", "--qx", "--qy", "--qz", "--qw")}
    q = np.array([v["qx"], v["qy"], v["qz"]])
    angle = 2 * np.arctan2(np.linalg.norm(q), v["qw"])
    R = rotvec_to_matrix(angle * q / np.linalg.norm(q))
    np.testing.assert_allclose(R, calib.T_base_cam[:3, :3], atol=1e-9)  # the file holds 12 digits
    np.testing.assert_allclose([v["x"], v["y"], v["z"]], calib.T_base_cam[:3, 3], atol=1e-15)
    assert "--child-frame-id camera_optical_frame" in line


def test_ros_distortion_models():
    assert ros_distortion(np.array([0.1, 0.2, 0.3, 0.4])) == ("plumb_bob", [0.1, 0.2, 0.3, 0.4, 0.0])
    assert ros_distortion(np.array([0.1, 0, 0, 0, 0.5, 0, 0, 0]))[0] == "plumb_bob"
    model, D = ros_distortion(np.array([0.1, 0, 0, 0, 0.5, 0.01, 0, 0]))
    assert model == "rational_polynomial" and len(D) == 8


def test_opencv_text_is_file_storage_yaml(calib):
    text = opencv_yaml(calib)
    fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), calib.K, atol=1e-12)


# ------------------------------------------------------------------------------------------------- the CLI
@pytest.mark.parametrize("fmt", ["opencv", "camera-info"])
def test_export_cli(calib, tmp_path, fmt):
    src, out = tmp_path / "calib.json", tmp_path / "out" / f"{fmt}.yaml"
    save(calib, src)
    r = CliRunner().invoke(calibrate, ["export", str(src), "--format", fmt, "-o", str(out)])
    assert r.exit_code == 0, r.output + repr(r.exception)
    assert r.output.strip() == f"wrote {out} ({fmt})"
    text = out.read_text()
    assert text == (opencv_yaml(calib) if fmt == "opencv" else camera_info_yaml(calib))


def test_export_cli_through_lyrn_with_a_camera_name(calib, tmp_path):
    src, out = tmp_path / "calib.json", tmp_path / "info.yaml"
    save(calib, src)
    args = ["calibrate", "export", str(src), "--format", "camera-info", "--camera-name", "ur5_cam",
            "-o", str(out)]
    r = CliRunner().invoke(cli.main, args)
    assert r.exit_code == 0, r.output + repr(r.exception)
    assert parse_block_yaml(out.read_text())["camera_name"] == "ur5_cam"


@pytest.mark.parametrize(
    "content, message",
    [
        ('{"schema_version": 1, "K": [[1', "is not valid JSON (corrupt or truncated)"),
        (json.dumps({"schema_version": 1}), "field 'K' is missing"),
    ],
)
def test_export_cli_corrupt_input_is_one_line(tmp_path, content, message):
    src, out = tmp_path / "bad.json", tmp_path / "x.yaml"
    src.write_text(content)
    for main, args in ((calibrate, []), (cli.main, ["calibrate"])):
        r = CliRunner().invoke(main, [*args, "export", str(src), "--format", "opencv", "-o", str(out)])
        assert r.exit_code == 1 and "Traceback" not in r.output
        errors = [ln for ln in r.output.splitlines() if ln.strip()]
        assert len(errors) == 1 and errors[0].startswith("Error: ") and message in errors[0], r.output
        assert str(src) in errors[0]
    assert not out.exists()


def test_export_cli_missing_file_and_bad_camera_name(tmp_path):
    r = CliRunner().invoke(calibrate, ["export", str(tmp_path / "none.json"), "--format", "opencv", "-o",
                                       str(tmp_path / "x.yaml")])
    assert r.exit_code == 1 and "cannot read calibration file" in r.output
    r = CliRunner().invoke(calibrate, ["export", str(tmp_path / "none.json"), "--format", "camera-info",
                                       "--camera-name", "my cam", "-o", str(tmp_path / "x.yaml")])
    assert r.exit_code == 2 and "camera_name must be letters, digits and '_'" in r.output
