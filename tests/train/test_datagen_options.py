"""Data generation's scene and image options: each changes what it says and nothing else, seeded.

Every variant is the default generator's config (``BASE``, the config of tests/train/test_datagen.py) with
one option set; samples of the same scene are compared against the default dataset's."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from lyrn_train.datagen import DatagenConfig, generate  # noqa: E402

BASE = DatagenConfig(preset="tiny", scenes=10, samples_per_scene=2, scenes_per_shard=2, seed=7)
LABELS = ("q", "V", "u", "T_base_goal", "n_instances", "ioc", "owner", "JtQJ", "followed", "scene_id",
          "split")


def _load_all(d):
    m = json.loads((Path(d) / "manifest.json").read_text())
    shards = [np.load(Path(d) / s["name"], allow_pickle=False) for s in m["shards"]]
    return m, {k: np.concatenate([z[k] for z in shards]) for k in shards[0].files}


def _generate(cfg, folder):
    generate(cfg, folder, workers=1, progress=False)
    return _load_all(folder)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return _generate(BASE, tmp_path_factory.mktemp("base"))[1]


def _same(a, b, keys, rows_a=slice(None), rows_b=slice(None)):
    for k in keys:
        np.testing.assert_array_equal(a[k][rows_a], b[k][rows_b], err_msg=k)


def test_an_option_at_its_default_keeps_the_digest_and_a_set_one_changes_it():
    assert replace(BASE, empty_fraction=0.0).digest() == BASE.digest()
    assert replace(BASE, empty_fraction=0.1).digest() != BASE.digest()
    with pytest.raises(ValueError, match="empty_fraction"):
        DatagenConfig(empty_fraction=1.5)


def test_empty_scenes_have_no_mug_no_label_and_leave_the_other_scenes_alone(base, tmp_path):
    m, a = _generate(replace(BASE, empty_fraction=0.5), tmp_path)
    assert m["config"]["empty_fraction"] == 0.5 and m["config_digest"] != BASE.digest()
    empty = a["n_instances"] == 0
    assert 0 < empty.sum() < len(empty)
    assert np.all(a["ioc"][empty] == 0) and np.all(a["owner"][empty] == -1)
    assert np.all(a["followed"][empty] == -1)
    for k in ("V", "u", "T_base_goal"):
        assert np.isnan(a[k][empty]).all(), k
    assert len(set(a["scene_id"][empty])) >= 1 and not np.array_equal(a["q"][empty][0], a["q"][empty][1])
    for scene in set(a["scene_id"][~empty].tolist()):  # scenes with mugs: the default's samples, bit for bit
        _same(a, base, (*LABELS, "image"), a["scene_id"] == scene, base["scene_id"] == scene)


def test_a_dataset_of_empty_scenes_loads_and_inspect_draws_no_owner(tmp_path):
    import cv2
    from click.testing import CliRunner

    from lyrn_runtime.cli import main
    from lyrn_train.dataset import LyrnDataset

    cfg = replace(BASE, empty_fraction=1.0, scenes=10, samples_per_scene=1)
    _, a = _generate(cfg, tmp_path / "d")
    assert np.all(a["n_instances"] == 0)
    ds = LyrnDataset(tmp_path / "d", "train")
    b = ds.batch(np.arange(len(ds)))
    assert float(b["ioc"].sum()) == 0.0 and float(b["V_cell"].abs().sum()) == 0.0
    out = tmp_path / "s.png"
    r = CliRunner().invoke(main, ["datagen", "inspect", str(tmp_path / "d"), "--index", "0", "-o", str(out)])
    assert r.exit_code == 0, r.output
    img, scale = cv2.imread(str(out)), 4
    plain = cv2.resize(cv2.cvtColor(a["image"][0], cv2.COLOR_RGB2BGR), (64 * scale, 64 * scale),
                       interpolation=cv2.INTER_NEAREST)
    off_grid = np.ones((64 * scale, 64 * scale), bool)
    off_grid[:: 8 * scale], off_grid[:, :: 8 * scale] = False, False
    off_grid[8 * scale - 1 :: 8 * scale], off_grid[:, 8 * scale - 1 :: 8 * scale] = False, False
    picture = img[: 64 * scale, : 64 * scale][off_grid].astype(int)
    assert np.abs(picture - plain[off_grid]).max() <= 1  # no owner shading
