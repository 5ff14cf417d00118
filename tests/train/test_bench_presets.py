"""``lyrn bench-preset``: the runtime bench on a random-weight preset network exported on the fly."""

import json

import pytest
from click.testing import CliRunner

pytest.importorskip("torch")
pytest.importorskip("onnx")

from lyrn_train import bench_presets  # noqa: E402


def test_preset_row_is_labelled_and_timed():
    res = bench_presets.run_preset_bench("tiny", frames=10, threads=1, frame_scale=0.1, clustering={})
    assert res["model"] == "random-init tiny graph (built on the fly)"
    assert res["input_size"] == 64 and res["grid"] == 8 and res["stages_ms"]["end_to_end"]["n"] == 10


def test_bench_preset_cmd_json(tmp_path, monkeypatch):
    monkeypatch.setattr("lyrn_runtime.bench.bench_clustering", lambda: {})
    out = tmp_path / "b.json"
    args = ["--preset", "tiny", "--frames", "10", "--threads", "1", "--frame-scale", "0.1"]
    r = CliRunner().invoke(bench_presets.bench_preset_cmd, [*args, "--json", str(out)])
    assert r.exit_code == 0, r.output + repr(r.exception)
    assert json.loads(out.read_text())["model"].startswith("random-init tiny")
