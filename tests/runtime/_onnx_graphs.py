"""Helpers: tiny ONNX graphs with constant, known output grids, built with onnx.helper."""

import numpy as np
import pytest

from lyrn_runtime.model_meta import ModelMeta, stamp_digest

S_IN, GRID = 32, 4


def make_meta(**kw) -> ModelMeta:
    d = dict(
        version="test",
        preset="test",
        input_size=S_IN,
        grid=GRID,
        crop=(256, 0, 768, 768),
        full_size=(1280, 768),
        resize="INTER_AREA",
        channel_order="RGB",
        normalisation="imagenet mean/std inside graph; input /255",
        ioc_threshold=0.6,
        momentum_eta=0.6,
        config_digest="0" * 64,
        lambda_diff=1.0,
        T_flange_tcp=np.eye(4),
        opset=17,
    )
    d.update(kw)
    return ModelMeta(**d)


def const_model_bytes(ioc, V, u, meta: ModelMeta | None = None, props: dict | None = None) -> bytes:
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    meta = meta or make_meta()
    outs = {
        "ioc": np.asarray(ioc, np.float32)[None],
        "V": np.asarray(V, np.float32)[None],
        "u": np.asarray(u, np.float32)[None],
    }
    nodes = [
        helper.make_node("Constant", [], [k], value=numpy_helper.from_array(v, k + "_c"))
        for k, v in outs.items()
    ]
    g = helper.make_graph(
        nodes,
        "const",
        [
            helper.make_tensor_value_info(
                "image", TensorProto.FLOAT, ["B", 3, meta.input_size, meta.input_size]
            ),
            helper.make_tensor_value_info("q", TensorProto.FLOAT, ["B", 6]),
        ],
        [helper.make_tensor_value_info(k, TensorProto.FLOAT, list(v.shape)) for k, v in outs.items()],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    for k, v in (props if props is not None else meta.to_props()).items():
        m.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(m)
    return stamp_digest(m.SerializeToString())


def grid_with_targets(targets, S=GRID):
    """targets: list of (cells [(r, c)], V, u (6,)) -> ioc, V, u grids (other cells IoC 0.1)."""
    ioc = np.full((S, S), 0.1)
    V = np.full((S, S), 5.0)
    u = np.zeros((S, S, 6))
    for cells, v, uu in targets:
        for r, c in cells:
            ioc[r, c], V[r, c], u[r, c] = 0.9, v, uu
    return ioc, V, u


def matrix_graph_bytes() -> bytes:
    """A graph of known matrix products, batch symbolic: x (B,3,8,8) -> Conv 4x3x3x3 pad 1 (4*64*27 = 6912
    MACs) -> grouped Conv 4x2x1x1, group 2, stride 2 (64*2 = 128) -> (B,64) -> Gemm transB by 5x64
    (5*64 = 320); the grouped output as (B,4,16) -> MatMul by 16x3 (4*16*3 = 192). 7552 MACs, parameters
    108 + 4 + 8 + 320 + 5 + 48 = 493 (the int64 reshape shapes are not parameters)."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)

    def init(name, *shape):
        return numpy_helper.from_array(rng.normal(0, 0.1, shape).astype(np.float32), name)

    inits = [init("w1", 4, 3, 3, 3), init("b1", 4), init("w2", 4, 2, 1, 1), init("w3", 5, 64), init("b3", 5),
             init("w4", 16, 3), numpy_helper.from_array(np.array([-1, 64], np.int64), "flat"),
             numpy_helper.from_array(np.array([-1, 4, 16], np.int64), "rows")]
    nodes = [
        helper.make_node("Conv", ["x", "w1", "b1"], ["c1"], pads=[1, 1, 1, 1], name="conv1"),
        helper.make_node("Conv", ["c1", "w2"], ["c2"], group=2, strides=[2, 2], name="conv2"),
        helper.make_node("Reshape", ["c2", "flat"], ["f"]),
        helper.make_node("Gemm", ["f", "w3", "b3"], ["g"], transB=1, name="gemm"),
        helper.make_node("Reshape", ["c2", "rows"], ["r"]),
        helper.make_node("MatMul", ["r", "w4"], ["mm"], name="matmul"),
    ]
    g = helper.make_graph(
        nodes, "matrix", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 3, 8, 8])],
        [helper.make_tensor_value_info("g", TensorProto.FLOAT, ["B", 5]),
         helper.make_tensor_value_info("mm", TensorProto.FLOAT, ["B", 4, 3])],
        initializer=inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m.SerializeToString()


def conv_policy_model_bytes(meta: ModelMeta | None = None) -> bytes:
    """A policy graph whose outputs depend on the image through one Conv: image (B,3,32,32) -> Conv
    1x3x8x8 stride 8 -> (B,4,4) as ``ioc`` (sigmoid) and ``V``; ``u`` = ``V`` repeated over 6 joints times
    q (16*192 = 3072 conv MACs)."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    meta = meta or make_meta()
    rng = np.random.default_rng(1)
    inits = [numpy_helper.from_array(rng.normal(0, 0.05, (1, 3, 8, 8)).astype(np.float32), "w"),
             numpy_helper.from_array(np.array([1], np.int64), "axis1"),
             numpy_helper.from_array(np.array([3], np.int64), "axis3"),
             numpy_helper.from_array(np.array([-1, 1, 1, 6], np.int64), "q4")]
    nodes = [
        helper.make_node("Conv", ["image", "w"], ["c"], strides=[8, 8], name="conv"),
        helper.make_node("Squeeze", ["c", "axis1"], ["V"]),
        helper.make_node("Sigmoid", ["V"], ["ioc"]),
        helper.make_node("Unsqueeze", ["V", "axis3"], ["V4"]),
        helper.make_node("Reshape", ["q", "q4"], ["qr"]),
        helper.make_node("Mul", ["V4", "qr"], ["u"]),
    ]
    S, S_in = meta.grid, meta.input_size
    g = helper.make_graph(
        nodes, "conv_policy",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["B", 3, S_in, S_in]),
         helper.make_tensor_value_info("q", TensorProto.FLOAT, ["B", 6])],
        [helper.make_tensor_value_info("ioc", TensorProto.FLOAT, ["B", S, S]),
         helper.make_tensor_value_info("V", TensorProto.FLOAT, ["B", S, S]),
         helper.make_tensor_value_info("u", TensorProto.FLOAT, ["B", S, S, 6])],
        initializer=inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    for k, v in meta.to_props().items():
        m.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(m)
    return stamp_digest(m.SerializeToString())
