"""The conv IoC head (presets.Preset.ioc_head): trained alone on a frozen model it leaves V and u as they
were; it travels through checkpoints and ONNX files; presets without it keep their old dicts."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from lyrn_train.network import LyrnNet
from lyrn_train.presets import IOC_HEAD_KEY, get_preset
from lyrn_train.train import TrainConfig, train


def _cfg(data, out, **kw):
    return TrainConfig(**{**dict(preset="tiny", data=str(data), out=str(out), epochs=1, batch_size=8,
                                 threads=1), **kw})


def test_presets_keep_their_dicts_and_the_conv_head_is_validated():
    assert "ioc_head" not in get_preset("edge").to_dict()
    assert replace(get_preset("edge"), ioc_head="conv").to_dict()["ioc_head"] == "conv"
    with pytest.raises(ValueError, match="ioc_head"):
        replace(get_preset("edge"), ioc_head="mlp")
    with pytest.raises(ValueError, match="ioc_head"):
        TrainConfig(data="d", out="o", ioc_head="mlp")


def test_conv_head_on_a_linear_init_keeps_V_and_u_and_exports(tiny_data, tmp_path):
    import onnx

    from lyrn_train.export import export_checkpoint
    from lyrn_train.onnx_import import model_from_onnx
    from lyrn_train.train import load_model

    train(_cfg(tiny_data, tmp_path / "a"), show_progress=False)
    init = tmp_path / "a" / "last.pt"
    train(_cfg(tiny_data, tmp_path / "b", init=str(init), trainable="ioc", ioc_head="conv",
               lambda_hardneg=0.8), show_progress=False)
    before, _ = load_model(init)
    after, ck = load_model(tmp_path / "b" / "last.pt")
    assert ck["config"]["preset"]["ioc_head"] == "conv" and after.preset.ioc_head == "conv"
    assert isinstance(after.ioc_branch, torch.nn.Sequential)
    x, q = torch.rand(3, 3, 64, 64), torch.rand(3, 6) - 0.5
    with torch.no_grad():
        (i0, V0, u0), (i1, V1, u1) = before(x, q), after(x, q)
    assert torch.equal(V0, V1) and torch.equal(u0, u1) and not torch.allclose(i0, i1)
    onnx_path = tmp_path / "b.onnx"
    export_checkpoint(tmp_path / "b" / "last.pt", onnx_path)
    meta = {p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}
    assert meta[IOC_HEAD_KEY] == "conv"
    back = model_from_onnx(onnx_path)
    with torch.no_grad():
        i2, V2, u2 = back(x, q)
    np.testing.assert_allclose(i2.numpy(), i1.numpy(), atol=1e-5)
    np.testing.assert_allclose(V2.numpy(), V1.numpy(), atol=1e-5)
    # the runtime reads it like any model
    from lyrn_runtime.policy import Policy

    assert Policy.load(onnx_path, threads=1).meta.grid == 8


def test_linear_models_export_without_the_key(tiny_data, tmp_path):
    import onnx

    from lyrn_train.export import export_checkpoint

    train(_cfg(tiny_data, tmp_path / "a"), show_progress=False)
    export_checkpoint(tmp_path / "a" / "last.pt", tmp_path / "a.onnx")
    assert IOC_HEAD_KEY not in {p.key for p in onnx.load(str(tmp_path / "a.onnx")).metadata_props}
    assert isinstance(LyrnNet(get_preset("tiny")).ioc_branch, torch.nn.Conv2d)


def test_conv_head_from_an_exported_linear_model(tiny_data, tmp_path):
    from lyrn_train.export import export_checkpoint
    from lyrn_train.onnx_import import model_from_onnx
    from lyrn_train.train import load_model

    train(_cfg(tiny_data, tmp_path / "a"), show_progress=False)
    export_checkpoint(tmp_path / "a" / "last.pt", tmp_path / "a.onnx")
    train(_cfg(tiny_data, tmp_path / "b", init=str(tmp_path / "a.onnx"), trainable="ioc", ioc_head="conv"),
          show_progress=False)
    src, (after, _) = model_from_onnx(tmp_path / "a.onnx"), load_model(tmp_path / "b" / "last.pt")
    x, q = torch.rand(2, 3, 64, 64), torch.rand(2, 6) - 0.5
    with torch.no_grad():
        (_, V0, u0), (_, V1, u1) = src(x, q), after(x, q)
    assert torch.equal(V0, V1) and torch.equal(u0, u1)
