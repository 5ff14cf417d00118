"""A sharded dataset folder written and resumed (format: docs/DESIGN.md): shard files of ``SHARD_KEYS``
(and the options' ``OPTIONAL_KEYS``), the same bytes for the same arrays; ``manifest.json``
(``build_manifest``); and ``generate``, which makes the missing shards on an executor and writes them
here. Any sampler with ``scene_samples(index)`` fills it (``scene_sampler.SceneSampler``, the default,
or ``dagger``'s closed-loop collector).
"""

from __future__ import annotations

import io
import json
import os
import time
import zipfile
from pathlib import Path

import click
import numpy as np

from lyrn_runtime import kinematics as kin
from lyrn_runtime.atomic import atomic_write_bytes, atomic_write_text
from lyrn_runtime.lyapunov import DEFAULT_CLF, MUG_SYMMETRY
from lyrn_train.datagen_config import DatagenConfig, ShardedConfig
from lyrn_train.executor import Executor, make_executor, run_unordered
from lyrn_train.presets import get_preset
from lyrn_train.scene_sampler import SceneSampler

DATASET_VERSION = 1


SHARD_KEYS = (
    "image",
    "q",
    "V",
    "u",
    "T_base_goal",
    "n_instances",
    "ioc",
    "owner",
    "JtQJ",
    "followed",
    "scene_id",
    "split",
)


def shard_name(i: int) -> str:
    return f"shard-{i:05d}.npz"


def shard_scenes(cfg: DatagenConfig, i: int) -> range:
    return range(i * cfg.scenes_per_shard, min((i + 1) * cfg.scenes_per_shard, cfg.scenes))


def npz_bytes(arrays: dict) -> bytes:
    """``np.savez_compressed`` of ``arrays`` with fixed member timestamps: the same arrays give the same
    bytes, whenever and wherever they are written (``np.load`` reads it)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in arrays.items():
            info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(v), allow_pickle=False)
    return buf.getvalue()


#: per-sample keys written only by the options that fill them (a default dataset has none of them):
#: ``lookalike_box`` (N, 6, 4) float32, the look-alikes' projected boxes (input px, NaN rows: none; through
#: the IoC's camera); ``camera_error`` (N, 2) float32, the rendering camera against the calibration (deg, m);
#: ``occluder`` (N, 4) float32, its box in fractions of the image (NaN: none); ``sensor`` (N, 3) float32, the
#: blur sigma (px), noise std (grey levels) and JPEG quality applied (0: not applied); ``near_miss`` (N, 3)
#: float32, the rollout goal's base-frame offset from the followed mug's (m, NaN: none); ``T_base_mug`` (N, K,
#: 4, 4) float32, ``keypoints`` (N, K, 9, 2) float32 and ``T_base_cam`` (N, 4, 4) float32 (``pose_labels``):
#: each instance's pose and its control points (``lyrn_runtime.pose_points``) in input px through the
#: rendering camera, NaN-padded, and that camera's pose
OPTIONAL_KEYS = (
    "lookalike_box", "camera_error", "occluder", "sensor", "near_miss", "T_base_mug", "keypoints",
    "T_base_cam",
)


def stack_samples(samples: list[dict]) -> dict:
    keys = SHARD_KEYS + tuple(k for k in OPTIONAL_KEYS if k in samples[0])
    return {k: np.stack([s[k] for s in samples]) for k in keys}


def shard_is_complete(path: Path) -> int | None:
    """Sample count of a readable shard with every key, else None."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if not all(k in z.files for k in SHARD_KEYS):
                return None
            return int(z["q"].shape[0])
    except Exception:
        return None


_WORKER: dict = {}


def _worker_init(sampler_cls, cfg):
    _WORKER["sampler"] = sampler_cls(cfg)


def _worker_shard(i: int) -> tuple[int, int, bytes]:
    """(shard index, sample count, the shard file's bytes); the caller writes the file."""
    sampler = _WORKER["sampler"]
    samples = [s for idx in shard_scenes(sampler.cfg, i) for s in sampler.scene_samples(idx)]
    if not samples:
        raise RuntimeError(f"shard {i} produced no sample (scenes {list(shard_scenes(sampler.cfg, i))})")
    return i, len(samples), npz_bytes(stack_samples(samples))


def build_manifest(cfg: ShardedConfig, calib, shards: list[dict], complete: bool) -> dict:
    """The dataset's manifest.json (format in docs/DESIGN.md); ``cfg`` also has ``preset``, ``seed`` and
    ``val_every`` (``DatagenConfig``, ``dagger.DaggerConfig``)."""
    p = get_preset(cfg.preset)
    n_val_scenes = sum(1 for i in range(cfg.scenes) if i % cfg.val_every == cfg.val_every - 1)
    return {
        "version": DATASET_VERSION,
        "preset": p.to_dict(),
        "input_size": p.input_size,
        "grid": p.grid,
        "K_max": cfg.k_max,
        "crop": list(calib.crop),
        "full_size": list(calib.image_size),
        "calibration": calib.to_dict(),
        "T_flange_tcp": kin.T_FLANGE_TCP.tolist(),
        "symmetry": {
            "continuous_z": MUG_SYMMETRY.continuous_z,
            "discrete": [list(map(list, R)) for R in MUG_SYMMETRY.discrete],
        },
        "channel_order": "RGB",
        "clf": DEFAULT_CLF.to_dict(),
        "u_bound_rad_s": DEFAULT_CLF.u_max,
        "config": cfg.to_dict(),
        "config_digest": cfg.digest(),
        "seed": cfg.seed,
        "n_scenes": cfg.scenes,
        "samples_per_scene": getattr(cfg, "samples_per_scene", None),
        "split": {
            "rule": f"scene_index % {cfg.val_every} == {cfg.val_every - 1} -> val",
            "val_scenes": n_val_scenes,
            "train_scenes": cfg.scenes - n_val_scenes,
        },
        "shards": shards,
        "counts": {"samples": sum(s["n"] for s in shards)},
        "versions": {"lyrn_dataset": DATASET_VERSION, "numpy": np.__version__},
        "complete": complete,
    }


def generate(
    cfg: DatagenConfig,
    out: str | os.PathLike,
    workers: int = 1,
    progress: bool = True,
    sampler_cls=None,
    label: str = "datagen",
    executor: Executor | None = None,
) -> dict:
    """Generate (or resume) the dataset ``out``; returns the manifest. ``sampler_cls(cfg)`` builds one
    worker's sampler, whose ``scene_samples(index)`` lists the samples of scene ``index`` (default
    ``SceneSampler``; ``lyrn_train.dagger`` passes its closed-loop collector). Shards are made on
    ``executor`` (default: a local pool of ``workers`` processes) and written here. The progress bar
    counts scenes."""
    sampler_cls = SceneSampler if sampler_cls is None else sampler_cls
    executor = make_executor(workers=workers) if executor is None else executor
    from calibration.io import load as load_calibration

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mpath = out / "manifest.json"
    if mpath.exists():
        old = json.loads(mpath.read_text())
        if old.get("config_digest") != cfg.digest():
            raise click.ClickException(f"{out} holds a dataset with another config; use a new --out folder")
    for tmp in out.glob(".shard-*.tmp*"):
        tmp.unlink()
    calib = load_calibration(None)
    done = {}
    for i in range(cfg.n_shards):
        n = shard_is_complete(out / shard_name(i))
        if n is not None:
            done[i] = n
    todo = [i for i in range(cfg.n_shards) if i not in done]

    def shards_list():
        return [
            {
                "name": shard_name(i),
                "n": done[i],
                "scene_range": [shard_scenes(cfg, i)[0], shard_scenes(cfg, i)[-1] + 1],
            }
            for i in sorted(done)
        ]

    atomic_write_text(mpath, json.dumps(build_manifest(cfg, calib, shards_list(), False), indent=1))
    t0 = time.monotonic()
    produced = 0
    with click.progressbar(
        length=cfg.scenes,
        label=label,
        show_pos=True,
        file=None if progress else open(os.devnull, "w"),
        item_show_func=lambda r: r,
    ) as bar:
        bar.update(sum(len(shard_scenes(cfg, i)) for i in done))
        init, files = (sampler_cls, cfg), cfg.input_files()
        with run_unordered(executor, _worker_init, init, _worker_shard, todo, files) as results:
            for i, n, data in results:
                atomic_write_bytes(out / shard_name(i), data)
                done[i] = n
                produced += n
                bar.current_item = f"{produced / max(time.monotonic() - t0, 1e-9):.1f} samples/s"
                bar.update(len(shard_scenes(cfg, i)))
                atomic_write_text(
                    mpath, json.dumps(build_manifest(cfg, calib, shards_list(), False), indent=1)
                )
    manifest = build_manifest(cfg, calib, shards_list(), True)
    manifest["generation"] = {
        "seconds": time.monotonic() - t0,
        "samples_generated": produced,
        **executor.cfg.record(),
    }
    atomic_write_text(mpath, json.dumps(manifest, indent=1))
    return manifest
