"""Data generation throughput: samples/s with N workers at a preset's resolution, and where the time goes.

.venv/bin/python benchmarks/bench_datagen.py --preset edge --workers 2 --scenes 60
"""

from __future__ import annotations

import tempfile
import time

import click
import numpy as np


@click.command()
@click.option("--preset", default="edge", show_default=True, help="Preset (input size / grid).")
@click.option("--workers", default=2, show_default=True, help="Worker processes.")
@click.option("--scenes", default=60, show_default=True, help="Scenes to generate (5 samples each).")
def main(preset, workers, scenes):
    from lyrn_train.datagen import DatagenConfig, SceneSampler, generate

    cfg = DatagenConfig(preset=preset, scenes=scenes, samples_per_scene=5, scenes_per_shard=10, seed=12345)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.monotonic()
        m = generate(cfg, d, workers=workers, progress=False)
        dt = time.monotonic() - t0
        size = sum(p.stat().st_size for p in __import__("pathlib").Path(d).glob("shard-*.npz"))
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

    q, g = s.scene.get_q(), s.scene.mug_goals()[0]
    t0 = time.perf_counter()
    for _ in range(200):
        clf_control(q, g)
    t["clf_control us"] = (time.perf_counter() - t0) / 200 * 1e6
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
