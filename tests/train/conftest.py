"""Fixtures for the training tests: a synthetic dataset in the documented shard format (DESIGN.md),
independent of the real generator. Each sample shows 1-3 coloured squares on a grey background; the
labels are smooth functions of the square's position and of q, so a tiny net can fit them quickly."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lyrn_runtime.lyapunov import jtqj
from lyrn_train.presets import get_preset


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _box_ioc(box, S: int, st: int) -> np.ndarray:
    """Fraction of each cell covered by the pixel box (x0, y0, x1, y1)."""
    edges = np.arange(S + 1) * st
    ox = np.clip(np.minimum(edges[1:], box[2]) - np.maximum(edges[:-1], box[0]), 0, None)
    oy = np.clip(np.minimum(edges[1:], box[3]) - np.maximum(edges[:-1], box[1]), 0, None)
    return (oy[:, None] * ox[None, :]) / float(st * st)


def synth_samples(n: int, preset_name: str = "tiny", seed: int = 0, K: int = 3) -> dict:
    p = get_preset(preset_name)
    size, S, st = p.input_size, p.grid, p.stride
    rng = np.random.default_rng(seed)
    colours = np.array([[220, 40, 40], [40, 200, 60], [50, 80, 230]], np.uint8)
    d = {
        "image": np.full((n, size, size, 3), 110, np.uint8),
        "q": rng.uniform(-1, 1, (n, 6)).astype(np.float32),
        "V": np.full((n, K), np.nan, np.float32),
        "u": np.full((n, K, 6), np.nan, np.float32),
        "T_base_goal": np.full((n, K, 4, 4), np.nan, np.float32),
        "n_instances": np.zeros(n, np.int8),
        "ioc": np.zeros((n, S, S), np.float32),
        "owner": np.full((n, S, S), -1, np.int8),
        "JtQJ": np.zeros((n, 6, 6), np.float32),
        "followed": np.zeros(n, np.int8),
        "scene_id": np.arange(n, dtype=np.int64),
        "split": (np.arange(n) % 5 == 4).astype(np.uint8),
    }
    for i in range(n):
        k_n = int(rng.integers(1, K + 1))
        d["n_instances"][i] = k_n
        d["JtQJ"][i] = jtqj(d["q"][i])
        for k in range(k_n):
            w = int(rng.integers(2 * st, 3 * st))
            x0, y0 = rng.integers(0, size - w, size=2)
            box = (x0, y0, x0 + w, y0 + w)
            d["image"][i, y0 : y0 + w, x0 : x0 + w] = colours[k % len(colours)]
            c = np.array([x0 + w / 2, y0 + w / 2]) / size
            d["V"][i, k] = 0.5 * (c[0] ** 2 + c[1]) + 0.1 * np.sin(d["q"][i, 0])
            d["u"][i, k] = np.concatenate([c - 0.5, 0.3 * np.cos(d["q"][i, :4])])
            cov = _box_ioc(box, S, st)
            take = cov > d["ioc"][i]
            d["ioc"][i] = np.maximum(d["ioc"][i], cov)
            d["owner"][i][take] = k
    return d


def write_dataset(
    folder, n: int = 40, preset_name: str = "tiny", seed: int = 0, shard_size: int = 16, K: int = 3
) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    p = get_preset(preset_name)
    d = synth_samples(n, preset_name, seed, K=K)
    shards = []
    for j, i0 in enumerate(range(0, n, shard_size)):
        name = f"shard-{j:05d}.npz"
        np.savez(folder / name, **{k: v[i0 : i0 + shard_size] for k, v in d.items()})
        shards.append(
            {"name": name, "n": min(shard_size, n - i0), "scene_range": [i0, min(n, i0 + shard_size)]}
        )
    manifest = {
        "version": "test",
        "preset": preset_name,
        "input_size": p.input_size,
        "grid": p.grid,
        "K_max": K,
        "channel_order": "RGB",
        "seed": seed,
        "n_scenes": n,
        "samples_per_scene": 1,
        "shards": shards,
        "counts": {"train": int((d["split"] == 0).sum()), "val": int((d["split"] == 1).sum())},
        "complete": True,
    }
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return d


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tinydata")
    write_dataset(folder, n=40)
    return folder


@pytest.fixture
def dataset_writer():
    """``write(folder, n=..., preset_name=..., seed=...)`` -> the synthetic arrays."""
    return write_dataset
