"""Closed-loop evaluation throughput: full-frame against crop-only camera frames on the same trajectories.

.venv/bin/python benchmarks/eval_throughput.py --model exports/lyrn-edge.onnx --trajectories 8

Runs the first N trajectories of a protocol (default table3) through ``lyrn_train.closed_loop.Evaluator``
in one process, each once with full frames (``Evaluator.crop_only = False``: the frame at
``network_render_scale``, cropped and resized by the policy) and once with crop-only frames
(``lyrn_runtime/sim/camera.py``), alternating which goes first so that a change of machine load falls on
both. Prints wall seconds per trajectory of each, their ratio, the time per rendered frame and the
per-trajectory outcomes (the two may differ: closed-loop outcomes are sensitive to small image changes).
"""

from __future__ import annotations

import json
import time

import click
import numpy as np


def _render_ms(camera, cr, crop_only: bool, n: int = 30) -> float:
    camera.network_frame(cr, crop_only)
    t0 = time.perf_counter()
    for _ in range(n):
        camera.network_frame(cr, crop_only)
    return (time.perf_counter() - t0) / n * 1e3


@click.command()
@click.option("--model", type=click.Path(exists=True, dir_okay=False), default="exports/lyrn-edge.onnx",
              show_default=True, help="ONNX model (from 'lyrn export').")
@click.option("--protocol", default="table3", show_default=True, help="Closed-loop protocol.")
@click.option("--trajectories", "n", type=click.IntRange(1, 400), default=8, show_default=True,
              help="The protocol's first N trajectories.")
@click.option("--threads", type=int, default=1, show_default=True, help="onnxruntime threads.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Write the timings and outcomes (s) here.")
def main(model, protocol, n, threads, json_path):
    from lyrn_train.closed_loop import PROTOCOLS, Evaluator, trajectories

    ev = Evaluator(model, False, PROTOCOLS[protocol], threads=threads)
    wall = {False: [], True: []}
    ok = {False: [], True: []}
    frames = {False: 0, True: 0}
    for i, tr in enumerate(trajectories(PROTOCOLS[protocol])[:n]):
        for crop_only in (i % 2 == 0, i % 2 == 1):  # alternate the order
            ev.crop_only = crop_only
            t0 = time.monotonic()
            r = ev.run(tr)
            wall[crop_only].append(time.monotonic() - t0)
            ok[crop_only].append(bool(r.success))
            frames[crop_only] += r.frames
        print(f"#{tr.index} mugs {tr.n_mugs}: full {wall[False][-1]:.2f} s ({ok[False][-1]}), "
              f"crop {wall[True][-1]:.2f} s ({ok[True][-1]})", flush=True)
    cam, cr = ev.scene.camera, ev.crop_resize
    ms = {c: float(np.median([_render_ms(cam, cr, c) for _ in range(3)])) for c in (False, True)}
    s_full, s_crop = (float(np.mean(wall[c])) for c in (False, True))
    print(f"{n} trajectories ({protocol}), 1 process: full frame {s_full:.2f} s/trajectory, crop-only "
          f"{s_crop:.2f} s/trajectory, ratio {s_full / s_crop:.2f}x; frame render {ms[False]:.1f} ms "
          f"against {ms[True]:.1f} ms; successes {sum(ok[False])} against {sum(ok[True])}, "
          f"{sum(a != b for a, b in zip(ok[False], ok[True], strict=True))} discordant")
    if json_path:
        from lyrn_runtime.atomic import atomic_write_text

        out = {"protocol": protocol, "model": model, "trajectories": n,
               "s_per_trajectory": {"full": s_full, "crop": s_crop}, "ratio": s_full / s_crop,
               "render_ms": {"full": ms[False], "crop": ms[True]},
               "frames": {"full": frames[False], "crop": frames[True]},
               "wall_s": {"full": wall[False], "crop": wall[True]},
               "success": {"full": ok[False], "crop": ok[True]}}
        atomic_write_text(json_path, json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
