"""The Ray executor's overhead against the local process pool on one data generation job: wall time of
each (alternating, ``--repeats`` times), the time to start a local Ray instance, and whether the shard
files are byte-identical.

    .venv/bin/python benchmarks/bench_executor.py [--preset tiny] [--scenes 40] [--workers 2] [--json F]
"""

from __future__ import annotations

import hashlib
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import click


def _digests(folder: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("shard-*.npz"))}


@click.command()
@click.option("--preset", default="tiny", show_default=True, help="Preset of the data.")
@click.option("--scenes", default=40, show_default=True, help="Scenes (5 samples each, 5 scenes per shard).")
@click.option("--workers", default=2, show_default=True, help="Pool processes and Ray actors.")
@click.option("--repeats", default=2, show_default=True, help="Runs of each executor, alternating.")
@click.option("--json", "json_path", default=None, help="Write the results here (JSON).")
def main(preset, scenes, workers, repeats, json_path):
    import ray

    from lyrn_train.datagen import DatagenConfig, generate
    from lyrn_train.executor import ExecutorConfig, make_executor

    cfg = DatagenConfig(preset=preset, scenes=scenes, samples_per_scene=5, scenes_per_shard=5, seed=11)
    t0 = time.monotonic()
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    ray_start = time.monotonic() - t0
    times: dict = {"pool": [], "ray": []}
    shards: dict = {}
    with tempfile.TemporaryDirectory() as d:
        for i in range(repeats):
            for kind in ("pool", "ray"):
                out = Path(d) / f"{kind}-{i}"
                t0 = time.monotonic()
                generate(cfg, out, progress=False, executor=make_executor(ExecutorConfig(kind, workers)))
                times[kind].append(time.monotonic() - t0)
                shards.setdefault(kind, _digests(out))
    ray.shutdown()
    res = {
        "preset": preset, "scenes": scenes, "samples": scenes * 5, "workers": workers,
        "ray_start_s": ray_start,
        "pool_s": times["pool"], "ray_s": times["ray"],
        "overhead_s_median": statistics.median(times["ray"]) - statistics.median(times["pool"]),
        "identical_shards": shards["pool"] == shards["ray"], "shards": len(shards["pool"]),
        "load_average_1min": os.getloadavg()[0],
    }
    pool_s, ray_s = statistics.median(times["pool"]), statistics.median(times["ray"])
    click.echo(f"{preset} {scenes} scenes x 5, {workers} workers: pool {pool_s:.2f} s, "
               f"ray {ray_s:.2f} s (median of {repeats}; + {ray_start:.1f} s to "
               f"start Ray), identical shards: {res['identical_shards']} ({res['shards']}), load "
               f"{res['load_average_1min']:.1f}")
    if json_path:
        Path(json_path).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
