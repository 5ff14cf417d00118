"""The option tests' reference: the default generator's config ``BASE`` (the config of
tests/train/test_datagen.py) and its label keys; each variant sets one option of ``BASE`` and compares its
samples of the same scene against the default dataset's."""

import json
from pathlib import Path

import numpy as np

from lyrn_train.datagen import DatagenConfig, generate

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


def _same(a, b, keys, rows_a=slice(None), rows_b=slice(None)):
    for k in keys:
        np.testing.assert_array_equal(a[k][rows_a], b[k][rows_b], err_msg=k)
