"""``lyrn evaluate frames``: the stream kinds, the look-alike scenes and the shares' arithmetic."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("pybullet")


def test_lookalike_streams_hold_lookalikes_and_no_mug_in_view():
    from lyrn_train.frame_check import _mugless_scene

    for k in range(3):
        scene, handles = _mugless_scene(2027, k, lookalikes=True)
        try:
            assert 1 <= len(handles) <= 3
            assert all(T[0, 3] > 4.0 for T in scene.mug_poses())  # every mug moved out of view
            plain, none = _mugless_scene(2027, k)
            assert none == [] and np.allclose(plain.get_q(), scene.get_q())  # same scene and start
            a, b = scene.camera.render(0.25), plain.camera.render(0.25)
            assert a.shape == b.shape and np.abs(a.astype(int) - b).max() > 50  # the look-alikes are seen
            plain.close()
        finally:
            scene.close()


def test_frames_command_reports_every_kind(tmp_path):
    from lyrn_train.export import random_model_onnx
    from lyrn_train.frame_check import KINDS, frames_cmd

    model = tmp_path / "tiny.onnx"
    random_model_onnx("tiny", model)
    js = tmp_path / "frames.json"
    res = CliRunner().invoke(frames_cmd, ["--model", str(model), "--streams", "2", "--steps", "3",
                                          "--json", str(js)])
    assert res.exit_code == 0, res.output
    kinds = json.loads(js.read_text())["kinds"]
    assert list(kinds) == list(KINDS) == ["noise", "black", "mugless", "lookalikes"]
    for r in kinds.values():
        assert r["steps"] == 6 and r["streams"] == 2
        assert 0.0 <= r["no_target_percent"] <= 100.0 and r["moved_percent"] in (0.0, 50.0, 100.0)
    assert "lookalikes" in res.output and 2 <= kinds["lookalikes"]["lookalikes_placed"] <= 6
    assert kinds["black"]["blank_percent"] == 100.0 and kinds["black"]["no_target_percent"] == 100.0
    assert kinds["noise"]["blank_percent"] == 0.0 and kinds["mugless"]["blank_percent"] == 0.0
    off = CliRunner().invoke(frames_cmd, ["--model", str(model), "--streams", "2", "--steps", "3",
                                          "--control", "blank_std=0", "--json", str(js)])
    assert off.exit_code == 0, off.output
    assert json.loads(js.read_text())["kinds"]["black"]["blank_percent"] == 0.0
