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


# ----------------------------------------------------------------------------- the tower head
def test_tower_head_shape_and_only_its_own_weights():
    p = replace(get_preset("edge"), ioc_head="tower")
    assert p.ioc_tower_widths == (32, 64, 128, 64) and p.to_dict()["ioc_head"] == "tower"
    m = LyrnNet(p)
    tower = sum(t.numel() for t in m.ioc_tower.parameters())
    assert 0.5e6 < tower < 1.0e6  # half the backbone's layers 2-4 and FPN
    from lyrn_train.train_loop import ioc_parameters

    own = {id(t) for t in ioc_parameters(m)}
    assert own == {id(t) for t in list(m.ioc_tower.parameters()) + list(m.ioc_branch.parameters())}


@pytest.mark.parametrize("head", ["conv", "tower"])
def test_ioc_only_step_equals_the_full_forward(head):
    """The IoC-only training pass (frozen weights without gradients) gives the full forward's IoC and the
    same gradients on the head's own weights."""
    from lyrn_train.loss import TrainStep
    from lyrn_train.train_loop import ioc_parameters, set_train_mode, trainable_parameters

    torch.manual_seed(0)
    m = LyrnNet(replace(get_preset("tiny"), ioc_head=head))
    trainable_parameters(m, "ioc")
    set_train_mode(m, "ioc")
    x, q = torch.rand(4, 3, 64, 64), torch.rand(4, 6) - 0.5
    grads, iocs = [], []
    for ioc_only in (False, True):
        out = TrainStep(m, ioc_only=ioc_only)(x, q)
        assert ("V" in out) is not ioc_only
        m.zero_grad(set_to_none=True)
        (out["ioc"] * torch.linspace(0, 1, 64).view(1, 8, 8)).sum().backward()
        grads.append([t.grad.clone() for t in ioc_parameters(m)])
        iocs.append(out["ioc"].detach().numpy())
    np.testing.assert_allclose(iocs[1], iocs[0], atol=1e-6)
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)
    assert TrainStep(LyrnNet(get_preset("tiny")), ioc_only=True)(x, q).keys() >= {"V", "u"}  # linear: full


def test_loss_without_V_has_the_ioc_terms_of_the_full_loss():
    from lyrn_train.loss import LossConfig, lyrn_loss

    g = torch.Generator().manual_seed(0)
    batch = {"ioc": (torch.rand(2, 4, 4, generator=g) > 0.6).float() * 0.8,
             "V_cell": torch.rand(2, 4, 4, generator=g), "u_cell": torch.rand(2, 4, 4, 6, generator=g)}
    full = {"ioc": torch.rand(2, 4, 4, generator=g), "V": torch.rand(2, 4, 4, generator=g),
            "u": torch.rand(2, 4, 4, 6, generator=g)}
    cfg = LossConfig(lambda_diff=0.0, lambda_hardneg=0.8)
    _, t_full = lyrn_loss(full, batch, cfg)
    total, t = lyrn_loss({"ioc": full["ioc"]}, batch, cfg)
    assert "V" not in t and "u" not in t
    for k in ("obj", "noobj", "hardneg"):
        assert float(t[k]) == pytest.approx(float(t_full[k]))
    expect = cfg.lambda_obj * t["obj"] + cfg.lambda_noobj * t["noobj"] + cfg.lambda_hardneg * t["hardneg"]
    assert float(total) == pytest.approx(float(expect))


def test_tower_on_an_exported_conv_model_keeps_V_and_u_and_round_trips(tiny_data, tmp_path):
    import onnx

    from lyrn_train.export import export_checkpoint
    from lyrn_train.onnx_import import model_from_onnx
    from lyrn_train.train import load_model

    train(_cfg(tiny_data, tmp_path / "a", ioc_head="conv"), show_progress=False)
    export_checkpoint(tmp_path / "a" / "last.pt", tmp_path / "a.onnx")
    train(_cfg(tiny_data, tmp_path / "b", init=str(tmp_path / "a.onnx"), trainable="ioc", ioc_head="tower",
               lambda_hardneg=0.8), show_progress=False)
    src, (after, ck) = model_from_onnx(tmp_path / "a.onnx"), load_model(tmp_path / "b" / "last.pt")
    assert ck["config"]["preset"]["ioc_head"] == "tower"
    fresh = LyrnNet(after.preset)
    assert not torch.equal(fresh.ioc_tower.layer2[0].bn1.running_mean,
                           after.ioc_tower.layer2[0].bn1.running_mean)  # the tower's batch norm trained
    for k, v in src.state_dict().items():
        if not k.startswith("ioc_branch."):
            assert torch.equal(v, after.state_dict()[k]), k  # every frozen weight and statistic as it was
    x, q = torch.rand(3, 3, 64, 64), torch.rand(3, 6) - 0.5
    with torch.no_grad():
        (i0, V0, u0), (i1, V1, u1) = src(x, q), after(x, q)
    assert torch.equal(V0, V1) and torch.equal(u0, u1) and not torch.allclose(i0, i1)
    export_checkpoint(tmp_path / "b" / "last.pt", tmp_path / "b.onnx")
    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "b.onnx")).metadata_props}
    assert meta[IOC_HEAD_KEY] == "tower"
    # lyrn.lambda_diff: the weight V and u were trained with (a's), not the IoC-only run's loss (0)
    a_meta = {p.key: p.value for p in onnx.load(str(tmp_path / "a.onnx")).metadata_props}
    assert ck["config"]["loss"]["lambda_diff"] == 0.0 and float(a_meta["lyrn.lambda_diff"]) > 0
    assert meta["lyrn.lambda_diff"] == a_meta["lyrn.lambda_diff"]
    train(_cfg(tiny_data, tmp_path / "c", init=str(tmp_path / "b" / "last.pt"), trainable="ioc",
               ioc_head="tower"), show_progress=False)  # a checkpoint init passes it on
    c_config = load_model(tmp_path / "c" / "last.pt")[1]["config"]
    assert c_config["vu_lambda_diff"] == float(a_meta["lyrn.lambda_diff"])
    back = model_from_onnx(tmp_path / "b.onnx")
    with torch.no_grad():
        i2, V2, _ = back(x, q)
    np.testing.assert_allclose(i2.numpy(), i1.numpy(), atol=1e-5)
    np.testing.assert_allclose(V2.numpy(), V1.numpy(), atol=1e-5)


def test_ioc_only_step_keeps_the_image_path_precision():
    """Under --precision bf16 the IoC-only pass runs the image path in bfloat16 like the full pass and
    returns float32."""
    from lyrn_train.loss import TrainStep

    torch.manual_seed(0)
    m = LyrnNet(replace(get_preset("tiny"), ioc_head="tower")).eval()
    x, q = torch.rand(2, 3, 64, 64), torch.rand(2, 6) - 0.5
    full = TrainStep(m, torch.bfloat16)(x, q)["ioc"]
    only = TrainStep(m, torch.bfloat16, ioc_only=True)(x, q)["ioc"]
    assert only.dtype == torch.float32
    torch.testing.assert_close(only, full)
    assert (only - TrainStep(m, ioc_only=True)(x, q)["ioc"]).abs().max() < 0.05
