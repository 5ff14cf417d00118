import numpy as np
import pytest
import torch

from lyrn_train.dataset import Augment, DatasetError, LyrnDataset, cell_targets, warp_ioc
from lyrn_train.presets import get_preset


def test_splits_and_cell_targets(tiny_data):
    tr, va = LyrnDataset(tiny_data, "train"), LyrnDataset(tiny_data, "val")
    assert (len(tr), len(va)) == (32, 8)
    assert tr.arrays["image"].dtype == np.uint8 and tr.arrays["image"].shape == (32, 64, 64, 3)
    b = tr.batch(np.arange(4))
    assert b["image"].shape == (4, 3, 64, 64) and b["image"].dtype == torch.float32
    assert float(b["image"].max()) <= 1.0
    own = tr.arrays["owner"][:4]
    for i, y, x in zip(*np.nonzero(own >= 0), strict=True):
        k = own[i, y, x]
        assert b["V_cell"][i, y, x] == pytest.approx(tr.arrays["V"][i, k])
        np.testing.assert_allclose(b["u_cell"][i, y, x].numpy(), tr.arrays["u"][i, k])
    assert float(b["V_cell"][torch.from_numpy(own < 0)].abs().sum()) == 0.0
    assert torch.isfinite(b["u_cell"]).all()


def test_max_samples_and_preset_mismatch(tiny_data):
    assert len(LyrnDataset(tiny_data, "train", max_samples=5)) == 5
    with pytest.raises(DatasetError, match="preset 'edge'"):
        LyrnDataset(tiny_data, "train", preset=get_preset("edge"))


def test_incomplete_dataset_is_refused(tmp_path, dataset_writer):
    dataset_writer(tmp_path, n=8)
    m = (tmp_path / "manifest.json").read_text().replace('"complete": true', '"complete": false')
    (tmp_path / "manifest.json").write_text(m)
    with pytest.raises(DatasetError, match="incomplete"):
        LyrnDataset(tmp_path)


def test_nan_padding_gives_zero_targets():
    V = np.array([[0.5, np.nan, np.nan]], np.float32)
    u = np.full((1, 3, 6), np.nan, np.float32)
    u[0, 0] = 1.0
    owner = np.array([[[0, -1], [-1, 0]]], np.int8)
    Vc, uc = cell_targets(V, u, owner)
    assert Vc.tolist() == [[[0.5, 0.0], [0.0, 0.5]]] and np.isfinite(uc).all() and uc[0, 0, 0, 0] == 1.0


def test_identity_warp_keeps_ioc_and_owner(tiny_data):
    ds = LyrnDataset(tiny_data, "train")
    M = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    for i in range(5):
        ioc, own = ds.arrays["ioc"][i], ds.arrays["owner"][i]
        io2, ow2 = warp_ioc(ioc, own, M, 64)
        np.testing.assert_allclose(io2, np.where(ioc >= 1e-3, ioc, 0), atol=1e-6)
        assert np.array_equal(ow2[ioc >= 1e-3], own[ioc >= 1e-3])


def test_shift_by_one_cell_moves_the_maps():
    ioc = np.zeros((8, 8), np.float32)
    owner = np.full((8, 8), -1, np.int8)
    ioc[2:4, 2:5], owner[2:4, 2:5] = 1.0, 1
    M = np.array([[1.0, 0, 8.0], [0, 1.0, 0]])  # +8 px = one cell to the right
    io2, ow2 = warp_ioc(ioc, owner, M, 64)
    np.testing.assert_allclose(io2, np.roll(ioc, 1, axis=1), atol=1e-6)
    assert np.array_equal(ow2, np.roll(owner, 1, axis=1))


def test_augmentation_is_seeded_and_consistent(tiny_data):
    ds, aug = LyrnDataset(tiny_data, "train"), Augment()
    a = ds.batch(np.arange(8), augment=aug, rng=np.random.default_rng(1))
    b = ds.batch(np.arange(8), augment=aug, rng=np.random.default_rng(1))
    c = ds.batch(np.arange(8), augment=aug, rng=np.random.default_rng(2))
    assert torch.equal(a["image"], b["image"]) and torch.equal(a["ioc"], b["ioc"])
    assert not torch.equal(a["image"], c["image"])
    assert float(a["image"].min()) >= 0 and float(a["image"].max()) <= 1
    # every object cell has a target, and warped coverage stays close to the stored one
    assert torch.isfinite(a["V_cell"]).all()
    ref = ds.batch(np.arange(8))["ioc"]
    assert float(a["ioc"].sum()) == pytest.approx(float(ref.sum()), rel=0.15)
    assert float((a["ioc"] > 0).sum()) == pytest.approx(float((ref > 0).sum()), rel=0.3)


def test_colour_jitter_bounds():
    aug = Augment()
    x = torch.full((4, 3, 8, 8), 0.5)
    y = aug.colour(x, np.random.default_rng(0))
    assert float((y - x).abs().max()) < 0.1  # grey stays near grey under 10 % jitter


def test_fused_colour_jitter_equals_step_by_step():
    x = torch.rand(3, 3, 5, 5)
    y = Augment().colour(x, np.random.default_rng(4))
    r = np.random.default_rng(4)  # same draws, applied one operation at a time
    f = r.uniform(0.9, 1.1, size=(3, 3)).astype(np.float32)
    theta = r.uniform(-1, 1, size=3) * 2 * np.pi * 0.05
    yiq = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
    for b in range(3):
        z = x[b].numpy().astype(float) * f[0, b]
        luma = np.tensordot(yiq[0], z, 1)
        z = (z - luma.mean()) * f[1, b] + luma.mean()
        luma = np.tensordot(yiq[0], z, 1)
        z = (z - luma) * f[2, b] + luma
        c, s = np.cos(theta[b]), np.sin(theta[b])
        R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        z = np.tensordot(np.linalg.inv(yiq) @ R @ yiq, z, 1)
        np.testing.assert_allclose(y[b].numpy(), np.clip(z, 0, 1), atol=1e-5)


def test_several_folders_concatenate_in_order_with_nan_padded_instances(tmp_path, dataset_writer):
    a = dataset_writer(tmp_path / "a", n=20, seed=1, K=3)
    b = dataset_writer(tmp_path / "b", n=10, seed=2, K=4)
    ds = LyrnDataset([tmp_path / "a", tmp_path / "b"], "train")
    na, nb = int((a["split"] == 0).sum()), int((b["split"] == 0).sum())
    assert len(ds) == na + nb and ds.arrays["V"].shape == (na + nb, 4)
    np.testing.assert_array_equal(ds.arrays["q"][:na], a["q"][a["split"] == 0])
    np.testing.assert_array_equal(ds.arrays["q"][na:], b["q"][b["split"] == 0])
    np.testing.assert_array_equal(ds.arrays["V"][:na, :3], a["V"][a["split"] == 0])
    assert np.isnan(ds.arrays["V"][:na, 3]).all() and np.isnan(ds.arrays["u"][:na, 3]).all()
    np.testing.assert_array_equal(ds.arrays["u"][na:], b["u"][b["split"] == 0])
    assert [m["seed"] for m in ds.manifests] == [1, 2] and ds.manifest["seed"] == 1
    assert torch.isfinite(ds.batch(np.arange(len(ds)))["V_cell"]).all()


def test_folders_of_different_grids_are_refused(tmp_path, dataset_writer):
    dataset_writer(tmp_path / "a", n=8)
    dataset_writer(tmp_path / "b", n=8, preset_name="edge")
    with pytest.raises(DatasetError, match="must share both"):
        LyrnDataset([tmp_path / "a", tmp_path / "b"])
