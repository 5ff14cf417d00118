import json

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


# ----------------------------------------------------------------------------- verification on load
def _rewrite_shard(path, **changes):
    """Rewrite the npz shard at ``path`` with arrays replaced (``key=array``) or dropped (``key=None``)."""
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            d.pop(k)
        else:
            d[k] = v
    np.savez(path, **d)


def _edit_manifest(folder, fn):
    m = json.loads((folder / "manifest.json").read_text())
    fn(m)
    (folder / "manifest.json").write_text(json.dumps(m))


@pytest.fixture
def data(tmp_path, dataset_writer):
    """A 40-sample dataset in 3 shards (16, 16, 8) that each test may corrupt; returns (folder, arrays)."""
    return tmp_path, dataset_writer(tmp_path, n=40)


SHARD1 = r"shard-00001\.npz"


def test_truncated_shard_is_named(data):
    folder, _ = data
    p = folder / "shard-00001.npz"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(DatasetError, match=SHARD1 + r" is not a readable \.npz archive \(truncated"):
        LyrnDataset(folder)


def test_non_zip_shard_is_named(data):
    folder, _ = data
    (folder / "shard-00001.npz").write_bytes(b"not a zip file at all" * 100)
    with pytest.raises(DatasetError, match=SHARD1 + r" is not a readable \.npz archive"):
        LyrnDataset(folder, "val")


def test_corrupt_array_data_is_named(data):
    folder, _ = data
    p = folder / "shard-00001.npz"
    b = bytearray(p.read_bytes())
    b[len(b) // 3 : len(b) // 3 + 64] = bytes(64)  # inside the image member (stored, CRC-checked)
    p.write_bytes(bytes(b))
    with pytest.raises(DatasetError, match=SHARD1 + r": array image cannot be read"):
        LyrnDataset(folder)


def test_missing_array_is_named(data):
    folder, _ = data
    _rewrite_shard(folder / "shard-00001.npz", owner=None)
    with pytest.raises(DatasetError, match=SHARD1 + r" lacks the array\(s\) \['owner'\]"):
        LyrnDataset(folder)


@pytest.mark.parametrize(
    ("key", "bad", "message"),
    [
        ("q", np.zeros((16, 5), np.float32), r"q has shape \(16, 5\), expected \(16, 6\)"),
        ("V", np.zeros((15, 3), np.float32), r"V has shape \(15, 3\), expected \(16, 3\) \(sample count"),
        ("u", np.zeros((16, 2, 6), np.float32), r"u has shape \(16, 2, 6\), expected \(16, 3, 6\)"),
        ("ioc", np.zeros((16, 4, 4), np.float32), r"ioc has shape \(16, 4, 4\), expected \(16, 8, 8\)"),
        ("image", np.zeros((16, 64, 64, 3), np.float32), r"image has dtype float32, expected uint8"),
        ("owner", np.zeros((16, 8, 8), np.float32), r"owner has dtype float32, expected signed int"),
    ],
)
def test_bad_shape_or_dtype_is_named(data, key, bad, message):
    folder, _ = data
    _rewrite_shard(folder / "shard-00001.npz", **{key: bad})
    with pytest.raises(DatasetError, match=SHARD1 + ": " + message):
        LyrnDataset(folder)


def test_nan_label_of_an_owning_instance_is_refused(data):
    folder, d = data
    V = d["V"][16:32].copy()
    i = int(np.flatnonzero(d["split"][16:32] == 0)[2])
    V[i, d["owner"][16 + i].max()] = np.nan
    _rewrite_shard(folder / "shard-00001.npz", V=V)
    with pytest.raises(DatasetError, match=SHARD1 + rf": sample {i}: V or u is NaN or infinite"):
        LyrnDataset(folder)


def test_nan_in_unused_instance_slots_is_allowed(data):
    folder, d = data
    assert np.isnan(d["V"]).any()  # the fixture pads scenes with fewer than K mugs
    V = d["V"].copy()
    owned = np.zeros_like(V, bool)
    for i in range(len(V)):
        owned[i, np.unique(d["owner"][i][d["owner"][i] >= 0])] = True
    V[~owned] = np.nan  # an instance that owns no cell may hold NaN too
    _rewrite_shard(folder / "shard-00001.npz", V=V[16:32])
    assert len(LyrnDataset(folder)) == 32


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["q"].__setitem__((2, 2), np.inf), r"sample 2: q is NaN or infinite"),
        (lambda d: d["ioc"].__setitem__((2, 0, 0), 1.5), r"sample 2: ioc is outside \[0, 1\]"),
        (lambda d: d["owner"].__setitem__((2, 0, 0), 7), r"sample 2: owner is outside \[-1, 2\]"),
        (lambda d: d["owner"].__setitem__(2, -1), r"sample 2: a cell with ioc > 0 has owner -1"),
    ],
)
def test_bad_values_are_named(tmp_path, dataset_writer, edit, message):
    d = dataset_writer(tmp_path, n=40)
    arrays = {k: v[16:32].copy() for k, v in d.items()}
    edit(arrays)
    _rewrite_shard(tmp_path / "shard-00001.npz", **arrays)
    with pytest.raises(DatasetError, match=SHARD1 + ": " + message):
        LyrnDataset(tmp_path)


def test_split_values_are_checked(data):
    folder, d = data
    _rewrite_shard(folder / "shard-00001.npz", split=np.full(16, 2, np.uint8))
    with pytest.raises(DatasetError, match=SHARD1 + r": split must be 0 \(train\) or 1 \(val\)"):
        LyrnDataset(folder)


def test_missing_listed_shard_is_named(data):
    folder, _ = data
    (folder / "shard-00002.npz").unlink()
    with pytest.raises(DatasetError, match=r"shards listed in .*manifest\.json are missing: \['shard-00002"):
        LyrnDataset(folder)


def test_unlisted_shard_is_refused(data):
    folder, _ = data
    (folder / "shard-00003.npz").write_bytes((folder / "shard-00000.npz").read_bytes())
    with pytest.raises(DatasetError, match=r"does not list: \['shard-00003\.npz'\]"):
        LyrnDataset(folder)


def test_corrupt_manifest_is_named(data):
    folder, _ = data
    (folder / "manifest.json").write_text('{"complete": true, "shards": [')
    with pytest.raises(DatasetError, match=r"manifest\.json is not valid JSON"):
        LyrnDataset(folder)


def test_shard_count_disagreeing_with_the_manifest_is_named(data):
    folder, _ = data

    def shift(m):  # same total, wrong per-shard counts
        m["shards"][0]["n"] -= 1
        m["shards"][1]["n"] += 1

    _edit_manifest(folder, shift)
    with pytest.raises(DatasetError, match=r"shard-00000\.npz: image has shape \(16, .*manifest n 15"):
        LyrnDataset(folder)


def test_total_count_disagreeing_with_the_shards_is_named(data):
    folder, _ = data
    _edit_manifest(folder, lambda m: m["counts"].update(samples=41))
    with pytest.raises(DatasetError, match=r"counts\.samples is 41 but its shards' 'n' add up to 40"):
        LyrnDataset(folder)


def test_split_counts_disagreeing_with_the_shards_are_named(data):
    folder, _ = data
    _edit_manifest(folder, lambda m: m["counts"].update(train=30, val=10))
    with pytest.raises(DatasetError, match=r"counts\.train is 30 but the shards hold 32 train samples"):
        LyrnDataset(folder, "val")


def test_split_rule_of_the_manifest_is_checked(data):
    folder, _ = data
    _edit_manifest(folder, lambda m: m.update(config={"val_every": 5}))
    assert len(LyrnDataset(folder, "val")) == 8  # the fixture's rule: scene % 5 == 4 -> val
    _edit_manifest(folder, lambda m: m.update(config={"val_every": 4}))
    with pytest.raises(DatasetError, match=r"shard-00000\.npz: sample 3 \(scene 3\) has split 0, but"):
        LyrnDataset(folder)
    _edit_manifest(folder, lambda m: m.update(config={}, split={"train_scenes": 30, "val_scenes": 8}))
    with pytest.raises(DatasetError, match=r"split\.train_scenes is 30 but the shards hold samples of 32"):
        LyrnDataset(folder)
