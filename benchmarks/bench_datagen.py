"""Data generation throughput: samples/s with N workers at a preset's resolution, and where the time goes.

.venv/bin/python benchmarks/bench_datagen.py --preset edge --workers 2 --scenes 60
.venv/bin/python benchmarks/bench_datagen.py --compare --scenes 40 --repeats 4 [--profile robust]

``--compare`` times ``lyrn datagen``'s generation (one worker, interleaved runs) in three modes on the same
config and checks that they write the same samples:
- ``full-numpy``: full frames cropped and resized (``SceneSampler.crop_only = False``), the numpy rollout;
- ``crop-numpy``: crop-only frames, the numpy rollout;
- ``crop-c``: crop-only frames, the C rollout (``lyrn_train/_rollout.c``), the default.
"""

from __future__ import annotations

import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import click
import numpy as np

from lyrn_train.scene_sampler import SceneSampler

MODES = ("full-numpy", "crop-numpy", "crop-c")


class _FullNumpy(SceneSampler):
    def __init__(self, cfg):
        super().__init__(cfg)
        self.crop_only, self.rollout_backend = False, "numpy"


class _CropNumpy(SceneSampler):
    def __init__(self, cfg):
        super().__init__(cfg)
        self.rollout_backend = "numpy"


class _CropC(SceneSampler):
    def __init__(self, cfg):
        super().__init__(cfg)
        self.rollout_backend = "c"


_SAMPLERS = dict(zip(MODES, (_FullNumpy, _CropNumpy, _CropC), strict=True))


def _load(d: Path) -> dict:
    m = json.loads((d / "manifest.json").read_text())
    shards = [np.load(d / s["name"], allow_pickle=False) for s in m["shards"]]
    return {k: np.concatenate([z[k] for z in shards]) for k in shards[0].files}


def _differences(a: dict, b: dict) -> dict:
    """{key: (values that differ, max |difference|)} over the keys where the two datasets differ."""
    out = {}
    for k in a:
        x, y = a[k], b[k]
        if x.shape != y.shape:
            out[k] = (x.size, float("inf"))
            continue
        xf, yf = x.astype(np.float64), y.astype(np.float64)
        same = (xf == yf) | (np.isnan(xf) & np.isnan(yf))
        if not same.all():
            out[k] = (int((~same).sum()), float(np.nanmax(np.abs(xf - yf))))
    return out


def compare(preset: str, scenes: int, repeats: int, seed: int, profile: str) -> None:
    from lyrn_train.datagen import DatagenConfig, generate

    cfg = DatagenConfig.from_profile(profile, preset=preset, scenes=scenes, samples_per_scene=5,
                                     scenes_per_shard=10, seed=seed, mugs=(1, 4))
    walls: dict[str, list[float]] = {m: [] for m in MODES}
    with tempfile.TemporaryDirectory() as tmp:
        kept: dict[str, dict] = {}
        with click.progressbar(length=repeats * len(MODES), label="datagen runs") as bar:
            for r in range(repeats):
                order = MODES if r % 2 == 0 else MODES[::-1]  # interleaved, alternating order
                for mode in order:
                    d = Path(tmp) / mode
                    shutil.rmtree(d, ignore_errors=True)
                    t0 = time.perf_counter()
                    generate(cfg, d, workers=1, progress=False, sampler_cls=_SAMPLERS[mode])
                    walls[mode].append(time.perf_counter() - t0)
                    if mode not in kept:
                        kept[mode] = _load(d)
                    bar.update(1)
    n = len(next(iter(kept.values()))["q"])
    print(f"{scenes} scenes ({profile} profile), {n} samples, 1 worker, {repeats} runs per mode "
          "(median wall):")
    base = statistics.median(walls["full-numpy"])
    for mode in MODES:
        w = statistics.median(walls[mode])
        print(f"  {mode:11s} {w:7.2f} s  {n / w:6.1f} samples/s  {base / w:5.2f}x of full-numpy")
    for mode in MODES[1:]:
        diff = _differences(kept["full-numpy"], kept[mode])
        text = ", ".join(f"{k}: {c} values, max {d:.2g}" for k, (c, d) in diff.items()) or "none"
        print(f"  {mode} against full-numpy, differing arrays: {text}")


@click.command()
@click.option("--preset", default="edge", show_default=True, help="Preset (input size / grid).")
@click.option("--workers", default=2, show_default=True, help="Worker processes.")
@click.option("--scenes", default=60, show_default=True, help="Scenes to generate (5 samples each).")
@click.option("--compare", "do_compare", is_flag=True,
              help="Time the three modes against each other (1 worker).")
@click.option("--repeats", default=4, show_default=True, help="--compare: runs per mode.")
@click.option("--seed", default=12345, show_default=True)
@click.option("--profile", default="default", show_default=True, help="--compare: datagen profile.")
def main(preset, workers, scenes, do_compare, repeats, seed, profile):
    if do_compare:
        compare(preset, scenes, repeats, seed, profile)
        return
    from lyrn_train.datagen import DatagenConfig, SceneSampler, generate

    cfg = DatagenConfig(preset=preset, scenes=scenes, samples_per_scene=5, scenes_per_shard=10, seed=seed)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.monotonic()
        m = generate(cfg, d, workers=workers, progress=False)
        dt = time.monotonic() - t0
        size = sum(p.stat().st_size for p in Path(d).glob("shard-*.npz"))
    n = m["counts"]["samples"]
    print(
        f"preset {preset}: {n} samples, {workers} workers: {n / dt:.1f} samples/s "
        f"({size / n * 1000 / 1e6:.1f} MB per 1000 samples on disk)"
    )
    # single-process profile of one scene's stages
    s = SceneSampler(DatagenConfig(preset=preset, scenes=1, samples_per_scene=5, seed=1))
    s.scene_samples(0)
    t = {}
    t0 = time.perf_counter()
    for _ in range(20):
        s.scene.render(s.render_scale)
    t["render ms"] = (time.perf_counter() - t0) / 20 * 1e3
    from lyrn_runtime.lyapunov import clf_control
    from lyrn_train.datagen_config import RolloutConfig
    from lyrn_train.scene_sampler import rollout

    q, g = s.scene.get_q(), s.scene.mug_goals()[0]
    t0 = time.perf_counter()
    for _ in range(200):
        clf_control(q, g)
    t["clf_control us"] = (time.perf_counter() - t0) / 200 * 1e6
    for backend in ("numpy", "c"):
        t0 = time.perf_counter()
        rollout(q, g, 6.0, RolloutConfig(), backend)  # 120 steps
        t[f"rollout 6 s ({backend}) ms"] = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    for i in range(5):
        s.scene_samples(i + 1)
    t["scene (5 samples) ms"] = (time.perf_counter() - t0) / 5 * 1e3
    print(
        "  ".join(f"{k}: {v:.1f}" for k, v in t.items()),
        f"(rollout <= {cfg.rollout.t_max / cfg.rollout.dt:.0f} steps)",
    )
    np.random.seed(0)


if __name__ == "__main__":
    main()
