import dataclasses

import numpy as np
import pytest
import torch

from lyrn_train.network import LyrnNet, load_pretrained_backbone, save_checkpoint
from lyrn_train.presets import get_preset
from lyrn_train.train import load_model

# torchvision.models.resnet18().state_dict(): conv weights and batch-norm prefixes (with channels),
# written out by hand; every batch norm holds weight, bias, running_mean, running_var (C,) and
# num_batches_tracked ().
TV_CONVS = [
    ("conv1.weight", (64, 3, 7, 7)),
    ("layer1.0.conv1.weight", (64, 64, 3, 3)),
    ("layer1.0.conv2.weight", (64, 64, 3, 3)),
    ("layer1.1.conv1.weight", (64, 64, 3, 3)),
    ("layer1.1.conv2.weight", (64, 64, 3, 3)),
    ("layer2.0.conv1.weight", (128, 64, 3, 3)),
    ("layer2.0.conv2.weight", (128, 128, 3, 3)),
    ("layer2.0.downsample.0.weight", (128, 64, 1, 1)),
    ("layer2.1.conv1.weight", (128, 128, 3, 3)),
    ("layer2.1.conv2.weight", (128, 128, 3, 3)),
    ("layer3.0.conv1.weight", (256, 128, 3, 3)),
    ("layer3.0.conv2.weight", (256, 256, 3, 3)),
    ("layer3.0.downsample.0.weight", (256, 128, 1, 1)),
    ("layer3.1.conv1.weight", (256, 256, 3, 3)),
    ("layer3.1.conv2.weight", (256, 256, 3, 3)),
    ("layer4.0.conv1.weight", (512, 256, 3, 3)),
    ("layer4.0.conv2.weight", (512, 512, 3, 3)),
    ("layer4.0.downsample.0.weight", (512, 256, 1, 1)),
    ("layer4.1.conv1.weight", (512, 512, 3, 3)),
    ("layer4.1.conv2.weight", (512, 512, 3, 3)),
]
TV_BNS = [
    ("bn1", 64),
    ("layer1.0.bn1", 64),
    ("layer1.0.bn2", 64),
    ("layer1.1.bn1", 64),
    ("layer1.1.bn2", 64),
    ("layer2.0.bn1", 128),
    ("layer2.0.bn2", 128),
    ("layer2.0.downsample.1", 128),
    ("layer2.1.bn1", 128),
    ("layer2.1.bn2", 128),
    ("layer3.0.bn1", 256),
    ("layer3.0.bn2", 256),
    ("layer3.0.downsample.1", 256),
    ("layer3.1.bn1", 256),
    ("layer3.1.bn2", 256),
    ("layer4.0.bn1", 512),
    ("layer4.0.bn2", 512),
    ("layer4.0.downsample.1", 512),
    ("layer4.1.bn1", 512),
    ("layer4.1.bn2", 512),
]
TV_FC = [("fc.weight", (1000, 512)), ("fc.bias", (1000,))]


def torchvision_resnet18_shapes() -> dict:
    d = dict(TV_CONVS)
    for p, c in TV_BNS:
        d.update(
            {
                f"{p}.weight": (c,),
                f"{p}.bias": (c,),
                f"{p}.running_mean": (c,),
                f"{p}.running_var": (c,),
                f"{p}.num_batches_tracked": (),
            }
        )
    return d


def test_full_width_backbone_has_torchvision_names_and_shapes():
    tv = torchvision_resnet18_shapes()
    assert len(tv) == 120  # 122 keys in torchvision's resnet18 minus fc.weight, fc.bias
    ours = {k: tuple(v.shape) for k, v in LyrnNet(get_preset("paper")).backbone.state_dict().items()}
    assert ours == tv


def test_pretrained_loads_local_torchvision_file(tmp_path):
    g = torch.Generator().manual_seed(0)
    sd = {
        k: (torch.randn(s, generator=g) if s else torch.tensor(7))
        for k, s in torchvision_resnet18_shapes().items()
    }
    sd.update({k: torch.zeros(s) for k, s in TV_FC})
    torch.save(sd, tmp_path / "resnet18.pth")
    model = LyrnNet(get_preset("paper"))
    rep = load_pretrained_backbone(model, tmp_path / "resnet18.pth")
    assert rep["missing"] == [] and sorted(rep["unexpected"]) == ["fc.bias", "fc.weight"]
    assert torch.equal(model.backbone.layer3[0].conv2.weight, sd["layer3.0.conv2.weight"])
    narrow = LyrnNet(get_preset("tiny"))  # other widths: every shaped tensor is reported, none loaded
    rep = load_pretrained_backbone(narrow, tmp_path / "resnet18.pth")
    assert "conv1.weight" in rep["shape_mismatch"] and "conv1.weight" in rep["missing"]


@pytest.mark.parametrize("name", ["tiny", "edge"])
def test_output_shapes_and_feature_reuse(name):
    p = get_preset(name)
    model = LyrnNet(p).eval()
    x, q = torch.rand(2, 3, p.input_size, p.input_size), torch.rand(2, 6)
    with torch.no_grad():
        ioc, V, u = model(x, q)
        f = model.features(x)
        ioc2, V2, u2 = model.head(f, q)
    S = p.grid
    assert ioc.shape == (2, S, S) and V.shape == (2, S, S) and u.shape == (2, S, S, 6)
    assert f.shape == (2, p.fpn_channels, S, S)
    assert torch.equal(V, V2) and torch.equal(u, u2) and torch.equal(ioc, ioc2)
    assert float(ioc.min()) >= 0 and float(ioc.max()) <= 1


def test_paper_preset_grid_13():
    p = get_preset("paper")
    model = LyrnNet(p).eval()
    with torch.no_grad():
        f = model.features(torch.rand(1, 3, p.input_size, p.input_size))
    assert f.shape == (1, 256, 13, 13)


def test_head_equals_tiling_q_and_concatenating():
    """The split first layer is the paper's tile-and-concatenate followed by a 1x1 conv (plain head)."""
    p = dataclasses.replace(get_preset("tiny"), kinematic_head=False)
    m = LyrnNet(p).eval()
    f, q = torch.randn(2, p.fpn_channels, p.grid, p.grid), torch.rand(2, 6)
    S = p.grid
    enc = torch.cat([torch.sin(q), torch.cos(q)], 1)[:, :, None, None].expand(-1, -1, S, S)
    xy = m.coords.expand(2, -1, -1, -1)
    W = torch.cat([m.embed_feat.weight, m.embed_q.weight[:, :, None, None], m.embed_coord.weight], 1)
    ref = torch.nn.functional.conv2d(torch.cat([f, enc, xy], 1), W, m.embed_feat.bias)
    emb = m.embed(f) + m.embed_q(enc[:, :, 0, 0])[:, :, None, None]
    assert torch.allclose(emb, ref, atol=1e-5)


def test_checkpoint_round_trip(tmp_path):
    p = get_preset("tiny")
    torch.manual_seed(3)
    model = LyrnNet(p)
    model.train()
    model(torch.rand(4, 3, 64, 64), torch.rand(4, 6))  # move batch-norm statistics
    model.eval()
    ck = {
        "model": model.state_dict(),
        "epoch": 2,
        "step": 9,
        "config": {"preset": p.to_dict()},
        "version": "x",
    }
    save_checkpoint(tmp_path / "m.pt", ck)
    assert [f.name for f in tmp_path.iterdir()] == ["m.pt"]  # no temp file left
    loaded, ck2 = load_model(tmp_path / "m.pt")
    x, q = torch.rand(2, 3, 64, 64), torch.rand(2, 6)
    with torch.no_grad():
        for a, b in zip(model(x, q), loaded(x, q), strict=True):
            np.testing.assert_array_equal(a.numpy(), b.numpy())
    assert ck2["step"] == 9 and loaded.preset == p
