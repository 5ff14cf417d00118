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
