"""``lyrn bench --compare``: setting parsing and the interleaved comparison on a small ONNX file."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from lyrn_runtime import bench, bench_compare
from lyrn_runtime.interleave import InterleaveConfig
from lyrn_runtime.policy import Feed, OrtOptions


def test_parse_setting():
    assert bench_compare.parse_setting("spinning=false", 2) == (2, OrtOptions(spinning=False))
    assert bench_compare.parse_setting("feed=binding,threads=1", 2) == (1, OrtOptions(feed=Feed.BINDING))
    assert bench_compare.parse_setting("block_base=4, pin_threads=on", 2) == (
        2, OrtOptions(block_base=4, pin_threads=True))
    bad_specs = (("nope=1", "field among"), ("spinning", "field among"), ("spinning=maybe", "true or false"),
                 ("threads=0", "threads must be"), ("feed=pipe", "pipe"))
    for bad, msg in bad_specs:
        with pytest.raises(ValueError, match=msg):
            bench_compare.parse_setting(bad, 2)


def test_standard_settings_change_one_field_each():
    std = bench_compare.standard_settings(2)
    assert "threads=1" in std and "threads=1" not in bench_compare.standard_settings(1)
    for s in std:
        threads, o = bench_compare.parse_setting(s, 2)
        changed = sum(getattr(o, f) != getattr(OrtOptions(), f) for f in vars(OrtOptions()))
        assert changed + (threads != 2) == 1, s
    assert bench_compare.expand(["standard", "spinning=false", "default"], 2) == std


@pytest.fixture
def conv_model(tmp_path):
    from _onnx_graphs import conv_policy_model_bytes

    p = tmp_path / "conv.onnx"
    p.write_bytes(conv_policy_model_bytes())
    return p


def test_run_compare_rows_and_table(conv_model):
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (77, 128, 3), dtype=np.uint8) for _ in range(2)]
    cfg = InterleaveConfig(blocks=2, warmup=1, settle=0.0, bootstrap=20)
    res = bench_compare.run_compare(conv_model, ["feed=binding", "spinning=false"], imgs, np.zeros((2, 6)),
                                    threads=1, frames=4, cfg=cfg)
    assert list(res["settings"]) == ["default", "feed=binding", "spinning=false"]
    assert res["frames_per_block"] == 2 and res["blocks"] == 2
    d, b = res["settings"]["default"], res["settings"]["feed=binding"]
    assert "ratio" not in d and d["end_to_end"]["n"] == 4 and b["options"]["feed"] == "binding"
    assert 0.0 <= d["preempted_steps"] <= 1.0
    r = b["ratio"]["end_to_end"]["p99"]
    assert r["lo"] <= r["ratio"] <= r["hi"] and set(b["ratio"]) == {"end_to_end", "inference"}
    table = bench_compare.format_compare(res)
    assert "interleaved comparison" in table and "feed=binding" in table and "load (1 min)" in table


def test_bench_cmd_compare_json_and_bad_setting(conv_model, tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "bench_clustering", lambda: {})
    out = tmp_path / "c.json"
    args = ["--model", str(conv_model), "--frames", "40", "--threads", "1", "--frame-scale", "0.1",
            "--no-floor"]
    r = CliRunner().invoke(bench.bench_cmd, [*args, "--compare", "feed=buffer", "--json", str(out)])
    assert r.exit_code == 0, r.output + repr(r.exception)
    res = json.loads(out.read_text())
    assert "floor" not in res and list(res["compare"]["settings"]) == ["default", "feed=buffer"]
    r = CliRunner().invoke(bench.bench_cmd, [*args, "--compare", "spin=false"])
    assert r.exit_code == 2 and "field among" in r.output


def test_a_setting_may_name_another_model(conv_model, tmp_path):
    """``model=PATH`` times another file under the setting's options, interleaved with the default."""
    other = tmp_path / "other.onnx"
    other.write_bytes(conv_model.read_bytes())
    assert bench_compare.split_model(f"model={other},threads=1") == ("threads=1", str(other))
    assert bench_compare.split_model("spinning=false") == ("spinning=false", None)
    for bad, msg in ((f"model={other},model={other}", "twice"), ("model=", "needs an ONNX file")):
        with pytest.raises(ValueError, match=msg):
            bench_compare.split_model(bad)
    with pytest.raises(ValueError, match="no file"):
        bench_compare.resolve_setting(f"model={tmp_path / 'missing.onnx'}", 2, conv_model)
    assert bench_compare.resolve_setting(f"model={other}", 2, conv_model) == (2, OrtOptions(), str(other))
    assert bench_compare.resolve_setting("spinning=false", 2, conv_model) == (
        2, OrtOptions(spinning=False), conv_model)
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (77, 128, 3), dtype=np.uint8) for _ in range(2)]
    cfg = InterleaveConfig(blocks=2, warmup=1, settle=0.0, bootstrap=20)
    res = bench_compare.run_compare(conv_model, [f"model={other}", f"model={other},feed=binding"], imgs,
                                    np.zeros((2, 6)), threads=1, frames=4, cfg=cfg)
    rows = res["settings"]
    assert rows["default"]["model"] == str(conv_model) and rows[f"model={other}"]["model"] == str(other)
    assert rows[f"model={other},feed=binding"]["options"]["feed"] == "binding"
    assert set(rows[f"model={other}"]["ratio"]) == {"end_to_end", "inference"}
    assert f"model={other}" in bench_compare.format_compare(res)


def test_bench_cmd_refuses_a_missing_model_setting(conv_model, tmp_path):
    r = CliRunner().invoke(bench.bench_cmd, ["--model", str(conv_model), "--frames", "40", "--no-floor",
                                             "--compare", f"model={tmp_path / 'nope.onnx'}"])
    assert r.exit_code == 2 and "no file" in r.output
