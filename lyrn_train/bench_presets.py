"""``lyrn bench-preset``: ``lyrn bench`` on a random-weight network of a preset (edge, paper, tiny).

A preset's latency needs no trained weights: the network is initialised from ``--seed``, exported to a
temporary ONNX file (torch) and timed by the runtime's ``run_bench``, so the row is measured exactly as
a shipped model's. Output (table, JSON keys) as ``lyrn bench``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import click

from lyrn_runtime.bench import bench_options, report, run_bench
from lyrn_train.export import random_model_onnx
from lyrn_train.presets import PRESETS


def run_preset_bench(
    preset: str = "edge",
    frames: int = 1000,
    threads: int = 2,
    frame_scale: float = 1.0,
    seed: int = 0,
    clustering: dict | None = None,
) -> dict:
    """``run_bench`` of a random-init ``preset`` network (weights from ``seed``), built on the fly."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"random-{preset}.onnx"
        random_model_onnx(preset, path, seed=seed)
        label = f"random-init {preset} graph (built on the fly)"
        return run_bench(path, frames, threads, frame_scale, label=label, clustering=clustering)


@click.command("bench-preset")
@click.option(
    "--preset",
    "presets",
    multiple=True,
    type=click.Choice(sorted(PRESETS)),
    help="Network preset to time with random weights; repeat to time several.  [default: edge]",
)
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the random weights.")
@bench_options
def bench_preset_cmd(presets, seed, frames, threads, frame_scale, json_path):
    """Time every runtime stage (p50/p99 ms) of a random-weight preset network, as 'lyrn bench' does."""
    results: list[dict] = []
    try:
        for p in presets or ("edge",):  # the clustering rows are timed once, with the first preset
            clustering = results[0]["clustering"] if results else None
            results.append(run_preset_bench(p, frames, threads, frame_scale, seed, clustering=clustering))
    except ImportError as e:  # the export needs torch and onnx
        raise click.ClickException(
            f"'lyrn bench-preset' needs the train extra ({e}): pip install 'lyrn[train]'"
        ) from e
    report(results, json_path)
