import json

import numpy as np
import pytest

from calibration import CalibrationError, load, save
from calibration.io import DEFAULT_PATH


def test_default_file_loads():
    c = load()
    assert c.image_size == (1280, 768) and c.crop == (256, 0, 768, 768)


def test_round_trip(tmp_path, synthetic):
    from calibration.solve import solve

    views, truth, _, guess, board = synthetic(8, n_views=10)
    c = solve(views, board, truth.image_size, T_flange_board_guess=guess).calibration
    p = tmp_path / "calib.json"
    save(c, p)
    c2 = load(p)
    for k in ("K", "dist", "T_base_cam"):
        np.testing.assert_allclose(getattr(c2, k), getattr(c, k), atol=1e-12)
    assert c2.image_size == c.image_size and c2.crop == c.crop and c2.table_height == c.table_height
    assert c2.residuals["rms_px"] == c.residuals["rms_px"] and c2.provenance["board"] == board.to_dict()
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write left no temp file
    assert p.stat().st_mode & 0o777 == 0o644


def _write(tmp_path, d):
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize(
    "field, value",
    [
        ("K", [[1, 0], [0, 1]]),
        ("K", [[-5, 0, 1], [0, 5, 1], [0, 0, 1]]),
        ("dist", [0.1, 0.2]),
        ("T_base_cam", [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        ("table_height", "low"),
        ("table_height", 12.0),
        ("crop", [1000, 0, 768, 768]),
        ("image_size", [0, 768]),
        ("schema_version", 99),
    ],
)
def test_corrupt_field_is_named(tmp_path, field, value):
    d = json.loads(DEFAULT_PATH.read_text())
    d[field] = value
    with pytest.raises(CalibrationError, match=f"'{field}'"):
        load(_write(tmp_path, d))


@pytest.mark.parametrize("field", ["K", "dist", "image_size", "T_base_cam", "table_height", "crop"])
def test_missing_field_is_named(tmp_path, field):
    d = json.loads(DEFAULT_PATH.read_text())
    del d[field]
    with pytest.raises(CalibrationError, match=f"'{field}'.*missing"):
        load(_write(tmp_path, d))


def test_not_json_and_missing_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"K": [[1, 0, ')
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load(p)
    with pytest.raises(CalibrationError, match="cannot read"):
        load(tmp_path / "nope.json")


def test_atomic_writers_are_the_runtimes():
    import lyrn_runtime.atomic
    from calibration import io

    assert io.atomic_write_text is lyrn_runtime.atomic.atomic_write_text
    assert io.atomic_write_bytes is lyrn_runtime.atomic.atomic_write_bytes


def test_atomic_write_replaces_whole_files_mode_0644(tmp_path):
    from lyrn_runtime.atomic import atomic_write_bytes, atomic_write_text

    p = tmp_path / "sub" / "a.json"
    atomic_write_text(p, "old")
    atomic_write_bytes(p, b"new")
    assert p.read_bytes() == b"new" and p.stat().st_mode & 0o777 == 0o644
    assert sorted(x.name for x in p.parent.iterdir()) == ["a.json"]


def test_atomic_path_keeps_the_suffix_and_the_old_file_on_error(tmp_path):
    from lyrn_runtime.atomic import atomic_path

    p = tmp_path / "v.mp4"
    p.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".mp4" and tmp.name.startswith(".v.")
        tmp.write_text("half")
        raise RuntimeError("writer failed")
    assert p.read_text() == "old" and sorted(x.name for x in tmp_path.iterdir()) == ["v.mp4"]
    with atomic_path(tmp_path / "noext", suffix=".png") as tmp:
        assert tmp.suffix == ".png"
        tmp.write_bytes(b"x")
    assert (tmp_path / "noext").read_bytes() == b"x"
