"""Fixtures of the runtime tests (helpers in _onnx_graphs.py)."""

import pytest
from _onnx_graphs import const_model_bytes


@pytest.fixture
def const_model(tmp_path):
    def build(ioc, V, u, meta=None, props=None, name="m.onnx"):
        p = tmp_path / name
        p.write_bytes(const_model_bytes(ioc, V, u, meta, props))
        return p

    return build
