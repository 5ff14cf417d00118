"""Calibration in the simulator (skipped when pybullet or the simulator is unavailable)."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("pybullet")
pytest.importorskip("lyrn_runtime.sim.scene")

from calibration import load  # noqa: E402
from calibration.cli import calibrate  # noqa: E402
from lyrn_runtime.calibration_file import load as runtime_load  # noqa: E402

TARGETS = {
    "camera_position_mm": 2.0,
    "camera_rotation_deg": 0.1,
    "focal_pct": 0.5,
    "table_height_mm": 1.0,
    "reprojection_rms_px": 0.5,
}


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("simcal")
    args = [
        "--sim",
        "--perturb-seed",
        "11",
        "--views",
        "14",
        "--table-views",
        "2",
        "--save-dir",
        str(d / "cap"),
        "--json",
        str(d / "out.json"),
        "-o",
        str(d / "calib.json"),
    ]
    r = CliRunner().invoke(calibrate, args)
    assert r.exit_code == 0, r.output + repr(r.exception)
    return d, json.loads((d / "out.json").read_text())


def test_sim_calibration_meets_targets(sim_run):
    d, s = sim_run
    for k, limit in TARGETS.items():
        assert s["errors"][k] <= limit, (k, s["errors"][k])
    assert s["passed"]
    c = load(d / "calib.json")  # the 'lyrn calibrate --sim' result passes the loader's checks
    assert runtime_load(d / "calib.json").to_dict() == c.to_dict()
    truth = np.asarray(s["truth"]["T_base_cam"])
    nominal = load()
    assert np.linalg.norm(truth[:3, 3] - nominal.T_base_cam[:3, 3]) > 0.01  # the camera really moved
    assert np.linalg.norm(c.T_base_cam[:3, 3] - truth[:3, 3]) < 2e-3


def test_from_dir_resolves_saved_capture(sim_run, tmp_path):
    d, s = sim_run
    r = CliRunner().invoke(calibrate, ["--from-dir", str(d / "cap"), "--json", str(tmp_path / "o.json")])
    assert r.exit_code == 0, r.output + repr(r.exception)
    s2 = json.loads((tmp_path / "o.json").read_text())
    assert s2["errors"]["camera_position_mm"] == pytest.approx(s["errors"]["camera_position_mm"], abs=1e-6)


def test_from_dir_without_views_is_a_clear_error(sim_run, tmp_path):
    d, _ = sim_run
    (tmp_path / "capture.json").write_text((d / "cap" / "capture.json").read_text())
    r = CliRunner().invoke(calibrate, ["--from-dir", str(tmp_path)])
    assert r.exit_code != 0 and "no views" in r.output
