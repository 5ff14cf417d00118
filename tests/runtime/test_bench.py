"""``lyrn bench`` on ONNX files (torch-free); the random-weight preset rows are tested in tests/train."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from lyrn_runtime import bench, cluster


def test_bench_clustering_rows_and_table():
    pytest.importorskip("sklearn")
    rows = bench.bench_clustering(sizes=(5, 20), reps=3)
    assert set(rows) == {"5", "20"}
    for r in rows.values():
        assert r["backend"] == cluster.BACKEND and r["same_labels"]
        assert r["ours_ms"]["n"] == 3 and r["ours_ms"]["p50"] > 0 and r["speedup_p50"] > 0
        assert ("ours_numpy_ms" in r) == (cluster.BACKEND == "c")
    res = dict(model="m", threads=1, frames=10, frame_size=[2, 2], input_size=128, grid=16,
               frames_source="synthetic", kept_cells_mean=3.0,
               stages_ms={"postprocess": {"p50": 0.1, "p99": 0.2, "n": 10}}, clustering=rows)
    table = bench.format_table(res)
    assert f"(ours: the {cluster.BACKEND} loop)" in table and "N = 20" in table


def test_synthetic_grid_keeps_the_requested_cells():
    ioc, V, u = bench.synthetic_grid(16, 40)
    assert int((ioc > 0.6).sum()) == 40 and V.shape == (16, 16) and u.shape == (16, 16, 6)


@pytest.fixture
def two_cluster_model(const_model):
    from _onnx_graphs import grid_with_targets

    targets = [([(0, 0), (0, 1)], 0.2, np.ones(6)), ([(3, 3)], 0.5, -np.ones(6))]
    return const_model(*grid_with_targets(targets))


def test_run_bench_times_an_onnx_file_without_torch(two_cluster_model):
    res = bench.run_bench(two_cluster_model, frames=10, threads=1, frame_scale=0.1, cells=(4,),
                          clustering={"5": {}})
    assert res["model"] == str(two_cluster_model) and res["clustering"] == {"5": {}}
    assert res["frames"] == 10 and res["frame_size"] == [128, 77] and res["kept_cells_mean"] == 3.0
    expected = {*bench.STAGES, "end_to_end", "undistort", "postprocess@4cells", "control@4cells"}
    assert set(res["stages_ms"]) == expected
    assert all(v["p50"] >= 0 and v["n"] >= 10 for v in res["stages_ms"].values())


def test_undistort_stage_times_a_real_remap():
    imgs = [np.full((77, 128, 3), 100, np.uint8)]
    ts = bench.time_undistort(imgs, 5)
    assert len(ts) == 5 and all(t > 0 for t in ts)


def test_bench_cmd_models_and_json(two_cluster_model, tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "bench_clustering", lambda: {})
    args = ["--frames", "10", "--threads", "1", "--frame-scale", "0.1"]
    one, two = tmp_path / "one.json", tmp_path / "two.json"
    r = CliRunner().invoke(bench.bench_cmd, ["--model", str(two_cluster_model), *args, "--json", str(one)])
    assert r.exit_code == 0, r.output + repr(r.exception)
    assert "stages_ms" in json.loads(one.read_text()) and one.stat().st_mode & 0o777 == 0o644
    m = str(two_cluster_model)
    r = CliRunner().invoke(bench.bench_cmd, ["--model", m, "--model", m, *args, "--json", str(two)])
    assert r.exit_code == 0, r.output + repr(r.exception)
    runs = json.loads(two.read_text())["runs"]
    assert [x["model"] for x in runs] == [m, m]
    assert all(x["quantization"] is None and set(x["cpu"]) == {"model", "int8_dot"} for x in runs)
    assert "weights: float32" in r.output and f"against {m}" in r.output  # the second model's ratios


def test_cpu_int8_reads_the_best_dot_product_path():
    def info(flags):
        return f"processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t: sse\n"

    assert bench.cpu_int8(info("fpu sse avx2 fma")) == {"model": "Some CPU", "int8_dot": "avx2"}
    assert bench.cpu_int8(info("avx2 avx512f avx512_vnni"))["int8_dot"] == "avx512_vnni"
    assert bench.cpu_int8(info("avx2 avx_vnni amx_int8 avx512_vnni"))["int8_dot"] == "amx_int8"
    assert bench.cpu_int8(info("sse sse2")) == {"model": "Some CPU", "int8_dot": None}
    assert bench.cpu_int8("") == {"model": None, "int8_dot": None}


def test_format_models_states_each_models_ratio_to_the_first():
    from lyrn_runtime.bench_report import format_models

    def run(name, inf, e2e, quant=None):
        return {"model": name, "quantization": quant,
                "stages_ms": {"inference": {"p50": inf, "p99": 2 * inf},
                              "end_to_end": {"p50": e2e, "p99": 2 * e2e}}}

    text = format_models([run("fp.onnx", 2.0, 4.0), run("q.onnx", 1.5, 3.5, "int8 static QDQ")])
    row = text.splitlines()[1]
    assert text.startswith("against fp.onnx") and "q.onnx (int8 static QDQ)" in row
    assert row.split()[-4:] == ["0.75x", "0.75x", "0.88x", "0.88x"]


def test_bench_cmd_without_model_points_at_bench_preset():
    r = CliRunner().invoke(bench.bench_cmd, [])
    assert r.exit_code == 2 and "lyrn bench-preset" in r.output


def test_run_bench_states_the_floor(tmp_path):
    from _onnx_graphs import conv_policy_model_bytes

    path = tmp_path / "conv.onnx"
    path.write_bytes(conv_policy_model_bytes())
    res = bench.run_bench(path, frames=10, threads=1, frame_scale=0.1, cells=(4,), clustering={})
    f = res["floor"]
    assert f["flops"] == 2 * 3072 and f["params"] == 192 and f["inference_ms"]["n"] == 20
    assert f["efficiency"]["ratio"] > 0 and "GEMM twin" in bench.format_table(res)


def test_tail_summary_finds_the_stage_of_the_slow_steps():
    n = 200
    stages = {"preprocess": [1e-3] * n, "inference": [2e-3] * n}
    stages["inference"][:2] = [12e-3, 12e-3]  # two slow steps, both in inference
    stages["end_to_end"] = [a + b for a, b in zip(stages["preprocess"], stages["inference"], strict=True)]
    switches = [1, 1] + [0] * (n - 2)
    t = bench.tail_summary(stages, switches, [3, 0, 0])
    ex = t["slowest_1pct_excess_ms"]
    assert ex["inference"] == pytest.approx(10.0) and ex["preprocess"] == pytest.approx(0.0)
    assert t["preempted_steps"] == pytest.approx(0.01) and t["preempted_slowest_1pct"] == 1.0
    assert t["end_to_end_unpreempted"]["p99"] == pytest.approx(3.0)
    assert "inference +10.00" in bench.format_tail(t) and "generation [3, 0, 0]" in bench.format_tail(t)


def test_the_floor_says_it_needs_onnx(two_cluster_model, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx raises ImportError
    res = bench.run_bench(two_cluster_model, frames=10, threads=1, frame_scale=0.1, cells=(4,), clustering={})
    assert "needs the onnx package" in res["floor"]["skipped"] and "pip install" in bench.format_table(res)
