"""The calibration file's loader: every field type- and range-checked, errors naming the file, the
field, the bound and the value received."""

import json

import numpy as np
import pytest

from lyrn_runtime import calibration_file as cf
from lyrn_runtime.calibration_file import DEFAULT_PATH, Calibration, CalibrationError, load
from lyrn_runtime.errors import LyrnError


@pytest.fixture
def default_dict():
    return json.loads(DEFAULT_PATH.read_text())


def _write(tmp_path, d) -> str:
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    return p


def _T(R=None, t=(0.75, -0.2, 0.75)):
    T = np.eye(4)
    T[:3, :3] = np.eye(3) if R is None else R
    T[:3, 3] = t
    return T.tolist()


def test_the_shipped_default_is_runtime_package_data():
    assert DEFAULT_PATH.parent.name == "lyrn_runtime" and DEFAULT_PATH.is_file()
    c = load()
    assert c.image_size == (1280, 768) and c.crop == (256, 0, 768, 768) and c.table_height == 0.0
    assert c.T_base_cam[2, 3] > c.table_height


def test_the_calibration_package_reexports_the_loader():
    import calibration
    import calibration.io

    assert calibration.io.load is load and calibration.Calibration is Calibration
    assert calibration.io.CalibrationError is CalibrationError and issubclass(CalibrationError, LyrnError)
    assert calibration.io.DEFAULT_PATH == DEFAULT_PATH


PP = "principal point (cx, cy) must be inside the 1280x768"
ORTHO = "rotation must be orthonormal (|R^T R - I| <= 1e-06)"


@pytest.mark.parametrize(
    "field, value, bound",
    [
        # booleans are not numbers
        ("table_height", True, "a number"),
        ("image_size", [True, True], "2 integers"),
        ("crop", [256, 0, True, 768], "4 integers"),
        ("K", [[True, 0, 640], [0, 1300, 384], [0, 0, 1]], "numbers"),
        ("dist", [False, 0, 0, 0, 0], "numbers"),
        ("T_base_cam", [[1, 0, 0, 0.75], [0, 1, 0, -0.2], [0, 0, 1, 0.75], [0, 0, 0, True]], "numbers"),
        ("schema_version", True, "1"),
        # other types
        ("K", [["1300", 0, 640], [0, 1300, 384], [0, 0, 1]], "numbers"),
        ("K", [[1300, 0, 640], [0, 1300], [0, 0, 1]], "3x3 matrix"),
        ("K", [[10**400, 0, 640], [0, 1300, 384], [0, 0, 1]], "finite numbers"),
        ("image_size", [1280.5, 768], "2 integers"),
        ("image_size", [1280, 768, 3], "2 integers"),
        ("crop", "256 0 768 768", "4 integers"),
        ("table_height", "low", "a number"),
        ("residuals", [1.0], "a JSON object"),
        ("provenance", "design", "a JSON object"),
        # image size
        ("image_size", [0, 768], "within [1, 65536] px"),
        ("image_size", [1280, -768], "within [1, 65536] px"),
        # intrinsics
        ("K", [[1, 0], [0, 1]], "3x3"),
        ("K", [[-5, 0, 640], [0, 1300, 384], [0, 0, 1]], "fx (K[0][0]) must be within [128, 25600] px"),
        ("K", [[1e6, 0, 640], [0, 1300, 384], [0, 0, 1]], "fx (K[0][0]) must be within [128, 25600] px"),
        ("K", [[1300, 0, 640], [0, 50, 384], [0, 0, 1]], "fy (K[1][1]) must be within [128, 25600] px"),
        ("K", [[1300, 0, 640], [0, 1300, 384], [0, 0, 2]], "[[fx, s, cx], [0, fy, cy], [0, 0, 1]]"),
        ("K", [[1300, 0, 640], [1, 1300, 384], [0, 0, 1]], "[[fx, s, cx], [0, fy, cy], [0, 0, 1]]"),
        ("K", [[1300, 0, 2000], [0, 1300, 384], [0, 0, 1]], PP),
        ("K", [[1300, 0, 640], [0, 1300, -1], [0, 0, 1]], PP),
        ("K", [[float("nan"), 0, 640], [0, 1300, 384], [0, 0, 1]], "finite 3x3"),
        # distortion
        ("dist", [0.1, 0.2], "4, 5 or 8 coefficients"),
        ("dist", [0, 0, 0, 0, 1e6], "finite coefficients within +-1000"),
        ("dist", [0, 0, 0, 0, float("inf")], "finite coefficients"),
        # camera pose
        ("T_base_cam", [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1], [0, 0, 0, 1]], ORTHO),
        ("T_base_cam", _T(np.diag([1.0, 1.0, -1.0])), "det R must be +1 within 1e-06"),
        ("T_base_cam", _T(np.eye(3) + 1e-4), ORTHO),
        ("T_base_cam", [*_T()[:3], [0, 0, 0.1, 1]], "last row 0 0 0 1"),
        ("T_base_cam", _T(t=(6.0, 0.0, 0.75)), "translation t must be within |t| < 5 m"),
        ("T_base_cam", _T(t=(0.75, -0.2, -0.1)), "camera z must be above the table (z > table_height = 0 m)"),
        ("T_base_cam", _T(t=(0.75, -0.2, float("nan"))), "finite 4x4"),
        ("T_base_cam", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "finite 4x4"),
        # table
        ("table_height", 12.0, "within 3 m of the base"),
        ("table_height", float("nan"), "finite height"),
        ("table_height", 0.8, "camera z must be above the table"),
        # crop
        ("crop", [1000, 0, 768, 768], "inside the 1280x768 image"),
        ("crop", [256, 0, 0, 768], "w, h > 0"),
        ("crop", [-1, 0, 768, 768], "inside the 1280x768 image"),
        ("crop", [256, 0, 768], "4 integers"),
        ("schema_version", 99, "1"),
    ],
)
def test_a_bad_field_is_rejected_with_file_field_bound_and_value(tmp_path, default_dict, field, value, bound):
    default_dict[field] = value
    p = _write(tmp_path, default_dict)
    with pytest.raises(CalibrationError) as e:
        load(p)
    msg = str(e.value)
    named = "T_base_cam" if bound.startswith("camera z") else field
    assert f"calibration file {p}" in msg and f"field '{named}'" in msg, msg
    assert bound in msg and ", got " in msg, msg


def test_the_message_holds_the_value_received(tmp_path, default_dict):
    default_dict["K"][0][0] = -5
    with pytest.raises(CalibrationError, match=r"got -5\.0$"):
        load(_write(tmp_path, default_dict))
    default_dict["K"][0][0] = 1300
    default_dict["table_height"] = True
    with pytest.raises(CalibrationError, match=r"must be a number \(m\), got True$"):
        load(_write(tmp_path, default_dict))


@pytest.mark.parametrize("field", ["schema_version", "K", "dist", "image_size", "T_base_cam", "table_height",
                                   "crop"])
def test_a_missing_field_is_named(tmp_path, default_dict, field):
    del default_dict[field]
    p = _write(tmp_path, default_dict)
    with pytest.raises(CalibrationError, match=f"calibration file {p}: field '{field}' is missing"):
        load(p)


@pytest.mark.parametrize(
    "content",
    [b'{"K": [[1, 0, ', b"", b"not json at all", b"\xff\xfe\x00garbage", b"[" * 100_000],
    ids=["truncated", "empty", "text", "binary", "deeply-nested"],
)
def test_a_corrupt_file_names_the_file(tmp_path, content):
    p = tmp_path / "bad.json"
    p.write_bytes(content)
    with pytest.raises(CalibrationError, match=f"calibration file {p} is not valid JSON"):
        load(p)


def test_not_an_object_and_missing_file(tmp_path):
    p = tmp_path / "list.json"
    p.write_text("[1, 2, 3]")
    with pytest.raises(CalibrationError, match=f"calibration file {p}: must hold a JSON object, got list"):
        load(p)
    with pytest.raises(CalibrationError, match="cannot read calibration file .*nope.json"):
        load(tmp_path / "nope.json")


def test_optional_blocks_may_be_absent(tmp_path, default_dict):
    del default_dict["residuals"], default_dict["provenance"]
    c = load(_write(tmp_path, default_dict))
    assert c.residuals == {} and c.provenance == {}


def test_in_memory_construction_is_checked_too():
    c = load()
    with pytest.raises(CalibrationError, match="calibration: field 'image_size'"):
        Calibration(c.K, c.dist, (True, 768), c.T_base_cam, c.table_height, c.crop)
    with pytest.raises(CalibrationError, match="field 'K'"):
        Calibration(c.K.astype(bool), c.dist, c.image_size, c.T_base_cam, c.table_height, c.crop)
    with pytest.raises(CalibrationError, match="field 'T_base_cam'"):
        Calibration(c.K, c.dist, c.image_size, c.T_base_cam, 1.0, c.crop)
    ok = Calibration(c.K, c.dist, np.array(c.image_size), c.T_base_cam, np.float32(0.0), list(c.crop))
    assert ok.image_size == (1280, 768) and isinstance(ok.table_height, float)


def test_limits_have_one_owner():
    assert cf.LIMITS == cf.CalibrationLimits() and cf.LIMITS.max_translation == 5.0
