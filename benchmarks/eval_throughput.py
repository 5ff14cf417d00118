"""Closed-loop evaluation throughput: full-frame against crop-only camera frames on the same trajectories.

.venv/bin/python benchmarks/eval_throughput.py --model exports/lyrn-edge.onnx --trajectories 8

Runs the first N trajectories of a protocol (default table3) through ``lyrn_train.closed_loop.Evaluator``
in one process, each in six modes, each one step from the next: ``drawn`` (full frames with the parked
bodies drawn, the renderer without ``SimScene._hide_parked``), ``full`` (``Evaluator.crop_only = False``:
the frame at ``network_render_scale``, cropped and resized by the policy), ``awake`` (crop-only frames,
``lyrn_runtime/sim/camera.py``, with the parked bodies awake, the physics without
``SimScene._sleep_parked``), ``whole`` (parked bodies asleep, every frame rendered whole, without
``lyrn_runtime/sim/backdrop.py``), ``tied`` (the backdrop, but a frame with a depth tie rendered whole,
without ``backdrop.depth_order``) and ``crop`` (the evaluation's setting: all of them), rotating the
order so that a change of machine load falls on all six.
Prints wall seconds per trajectory and per policy frame of each, the ratios to ``crop``, the time per
rendered frame and the outcomes (they may differ: a closed loop amplifies small image changes).
"""

from __future__ import annotations

import json
import time
from contextlib import contextmanager

import click
import numpy as np


def _render_ms(camera, cr, crop_only: bool, n: int = 30) -> float:
    camera.network_frame(cr, crop_only)
    t0 = time.perf_counter()
    for _ in range(n):
        camera.network_frame(cr, crop_only)
    return (time.perf_counter() - t0) / n * 1e3


MODES = ("drawn", "full", "awake", "whole", "tied", "crop")


@contextmanager
def _mode(mode: str):
    """``drawn``: reset leaves the parked bodies opaque (the renderer before they were hidden); ``drawn``,
    ``full`` and ``awake``: it leaves them awake (the physics before they were put to sleep); all but
    ``crop`` and ``tied``: every frame is rendered whole (no backdrop); ``tied``: a frame with a depth tie is
    rendered whole (ties not ordered)."""
    from lyrn_runtime.sim.backdrop import Backdrop
    from lyrn_runtime.sim.scene import SimScene

    hide, sleep, compose = SimScene._hide_parked, SimScene._sleep_parked, Backdrop.render
    if mode == "drawn":
        SimScene._hide_parked = lambda self: None
    if mode in ("drawn", "full", "awake"):
        SimScene._sleep_parked = lambda self: None
    if mode == "tied":
        Backdrop.render = lambda self, key, draw, near_far=None: compose(self, key, draw, None)
    elif mode != "crop":
        Backdrop.render = lambda self, key, draw, near_far=None: None
    try:
        yield
    finally:
        SimScene._hide_parked, SimScene._sleep_parked, Backdrop.render = hide, sleep, compose


@click.command()
@click.option("--model", type=click.Path(exists=True, dir_okay=False), default="exports/lyrn-edge.onnx",
              show_default=True, help="ONNX model (from 'lyrn export').")
@click.option("--protocol", default="table3", show_default=True, help="Closed-loop protocol.")
@click.option("--trajectories", "n", type=click.IntRange(1, 400), default=8, show_default=True,
              help="The protocol's first N trajectories.")
@click.option("--threads", type=int, default=1, show_default=True, help="onnxruntime threads.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Write the timings (s) and outcomes here.")
def main(model, protocol, n, threads, json_path):
    from lyrn_train.closed_loop import PROTOCOLS, Evaluator, trajectories

    ev = Evaluator(model, False, PROTOCOLS[protocol], threads=threads)
    wall = {m: [] for m in MODES}
    ok = {m: [] for m in MODES}
    frames = {m: [] for m in MODES}
    for i, tr in enumerate(trajectories(PROTOCOLS[protocol])[:n]):
        k = i % len(MODES)
        for mode in MODES[k:] + MODES[:k]:  # rotate the order
            ev.crop_only = mode in ("awake", "whole", "tied", "crop")
            with _mode(mode):
                t0 = time.monotonic()
                r = ev.run(tr)
                wall[mode].append(time.monotonic() - t0)
            ok[mode].append(bool(r.success))
            frames[mode].append(r.frames)
        print(f"#{tr.index} mugs {tr.n_mugs}: " + ", ".join(
            f"{m} {wall[m][-1]:.2f} s {frames[m][-1]} frames ({ok[m][-1]})" for m in MODES), flush=True)
    cam, cr = ev.scene.camera, ev.crop_resize
    ms = {c: float(np.median([_render_ms(cam, cr, c) for _ in range(3)])) for c in (False, True)}
    per_traj = {m: float(np.mean(wall[m])) for m in MODES}
    per_frame = {m: 1e3 * sum(wall[m]) / sum(frames[m]) for m in MODES}
    print(f"{n} trajectories ({protocol}), 1 process, s/trajectory: " + ", ".join(
        f"{m} {per_traj[m]:.2f}" for m in MODES) + "; ms/frame: " + ", ".join(
        f"{m} {per_frame[m]:.1f}" for m in MODES))
    print("ratios to crop, per trajectory: " + ", ".join(
        f"{m} {per_traj[m] / per_traj['crop']:.2f}x" for m in MODES[:-1]) + "; per frame: " + ", ".join(
        f"{m} {per_frame[m] / per_frame['crop']:.2f}x" for m in MODES[:-1]))
    print(f"frame render: full {ms[False]:.1f} ms, crop {ms[True]:.1f} ms; successes " + ", ".join(
        f"{m} {sum(ok[m])}" for m in MODES) + f"; full/crop discordant: "
        f"{sum(a != b for a, b in zip(ok['full'], ok['crop'], strict=True))}")
    if json_path:
        from lyrn_runtime.atomic import atomic_write_text

        out = {"protocol": protocol, "model": model, "trajectories": n, "s_per_trajectory": per_traj,
               "ms_per_frame": per_frame, "render_ms": {"full": ms[False], "crop": ms[True]},
               "frames": frames, "wall_s": wall, "success": ok}
        atomic_write_text(json_path, json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
