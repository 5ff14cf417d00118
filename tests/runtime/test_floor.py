"""The floor: FLOPs and parameters counted from the ONNX graph against hand-computed values, the GEMM twin,
onnxruntime's profile and the interleaved efficiency."""

import numpy as np
import pytest
from _onnx_graphs import conv_policy_model_bytes, matrix_graph_bytes

from lyrn_runtime import floor

pytest.importorskip("onnx")


def test_network_cost_matches_the_hand_count():
    c = floor.network_cost(matrix_graph_bytes())
    assert c["macs"] == 6912 + 128 + 320 + 192 and c["flops"] == 2 * c["macs"]
    assert c["flops_by_op"] == {"Conv": 2 * (6912 + 128), "Gemm": 2 * 320, "MatMul": 2 * 192}
    assert c["params"] == 493
    assert (c["counted_nodes"], c["guessed_nodes"], c["skipped_nodes"]) == (4, 0, 0)
    gemms = {p.name: p.gemm for p in c["products"]}
    # im2col: (batch, M = C_out / g, K = C_in / g kh kw, N = H_out W_out); a grouped conv is g products
    assert gemms == {"conv1": (1, 4, 27, 64), "conv2": (2, 2, 2, 16), "gemm": (1, 1, 64, 5),
                     "matmul": (1, 4, 16, 3)}


def test_network_cost_from_a_path(tmp_path):
    p = tmp_path / "m.onnx"
    p.write_bytes(matrix_graph_bytes())
    assert floor.network_cost(p)["macs"] == 7552


def test_the_twin_holds_the_same_products_and_computes_them():
    products = floor.network_cost(matrix_graph_bytes())["products"]
    twin = floor.twin_graph(products)
    assert floor.network_cost(twin)["macs"] == 7552  # one MatMul per product, same MACs
    import onnx
    import onnxruntime as ort
    from onnx import numpy_helper

    m = onnx.load_model_from_string(twin)
    w = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    sess = ort.InferenceSession(twin, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feeds = {i.name: rng.normal(0, 1, i.shape).astype(np.float32) for i in sess.get_inputs()}
    outs = sess.run(None, feeds)
    for i, y in enumerate(outs):
        np.testing.assert_allclose(y, feeds[f"x{i}"] @ w[f"w{i}"], rtol=1e-5, atol=1e-5)


def test_bound_graph_runs_the_peak_gemm():
    g = floor.BoundGraph(floor.peak_graph(32), threads=1)
    g.run()
    assert floor.network_cost(floor.peak_graph(32))["macs"] == 32**3


def test_op_profile_groups_the_optimised_graph():
    import onnxruntime as ort

    from lyrn_runtime.policy import make_session_options

    model = matrix_graph_bytes()

    def build(prefix):
        so = make_session_options(1)
        so.enable_profiling, so.profile_file_prefix = True, prefix
        return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])

    x = np.random.default_rng(0).normal(0, 1, (1, 3, 8, 8)).astype(np.float32)
    prof = floor.op_profile(build, {"x": x}, runs=5)
    assert prof["runs"] == 5 and prof["model_run_ms_p50"] > 0
    assert prof["groups"]["conv"]["nodes"] >= 1 and prof["kernels_ms"] > 0
    assert sum(g["nodes"] for g in prof["groups"].values()) == sum(v["nodes"] for v in prof["by_op"].values())


def test_run_floor_on_a_policy(tmp_path):
    from lyrn_runtime.policy import Policy

    path = tmp_path / "conv.onnx"
    path.write_bytes(conv_policy_model_bytes())
    pol = Policy.load(path, threads=1)
    rgb = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    cfg = floor.FloorConfig(runs=4, blocks=2, peak_size=32, profile_runs=3)
    res = floor.run_floor(pol, path.read_bytes(), rgb, np.zeros(6), threads=1, cfg=cfg)
    assert res["flops"] == 2 * 3072 and res["counted_nodes"] == 1
    assert res["inference_ms"]["n"] == 4 and res["twin_ms"]["n"] == 4
    assert res["efficiency"]["lo"] <= res["efficiency"]["ratio"] <= res["efficiency"]["hi"]
    assert res["network_gflops"] > 0 and res["peak_gemm"]["gflops"] > 0 and res["profile"]["runs"] == 3
    assert set(res["load_1min"]) == {"start", "end", "min", "max"}
    text = floor.format_floor(res)
    assert "MFLOPs per frame" in text and "GEMM twin" in text and "efficiency" in text


def test_run_floor_without_matrix_products(const_model):
    from _onnx_graphs import grid_with_targets

    from lyrn_runtime.policy import Policy

    path = const_model(*grid_with_targets([]))
    pol = Policy.load(path, threads=1)
    res = floor.run_floor(pol, path.read_bytes(), np.zeros((32, 32, 3), np.uint8), np.zeros(6), threads=1)
    assert res["flops"] == 0 and "no matrix products" in res["skipped"]


def test_floor_config_validates():
    with pytest.raises(ValueError, match="runs must be >= 2"):
        floor.FloorConfig(runs=1)
