"""The network crop's shrink: ``lyrn_runtime._area`` against OpenCV, interleaved, on camera frames.

``preprocess`` shrinks an integer-factor crop with the C loop of ``lyrn_runtime._area`` and any other
crop with ``cv2.resize(INTER_AREA)``; both give the same bytes. This times the two, each followed by
the BGR -> RGB order the network takes, in alternating blocks of ``--block`` calls on simulator frames at
the model's full camera size (the 768 px crop of 1280 x 768, 6 x 6), so that machine load falls on both
alike, and prints the median and p99 of each and the ratio of the medians with a bootstrap interval over
the blocks:

    .venv/bin/python benchmarks/area_resize.py --calls 4000 --json out/area-resize.json
"""

from __future__ import annotations

import json
import time

import click
import numpy as np

from calibration.io import atomic_write_bytes
from lyrn_runtime import preprocess as P


def opencv_rgb(frame: np.ndarray, cr: P.CropResize) -> np.ndarray:
    """What ``preprocess`` computes without the C loop (``shrink_opencv``), from the crop on."""
    return P.shrink_opencv(frame, cr.crop_at_scale(frame.shape[1], frame.shape[0]), cr.input_size)


def interleaved(fns: dict, frames: list, calls: int, block: int, seed: int = 0) -> dict:
    """Per name in ``fns`` (``fn(frame)``), the seconds of each of ``calls`` calls, in alternating blocks;
    the order inside each pair of blocks is drawn at random."""
    rng = np.random.default_rng(seed)
    times = {k: [] for k in fns}
    blocks = {k: [] for k in fns}
    names = list(fns)
    for f in frames[:2]:
        for fn in fns.values():
            fn(f)
    for b in range(max(calls // block, 1)):
        for k in rng.permutation(names):
            ts = []
            for i in range(block):
                f = frames[(b * block + i) % len(frames)]
                t = time.perf_counter()
                fns[k](f)
                ts.append(time.perf_counter() - t)
            times[k] += ts
            blocks[k].append(float(np.median(ts)))
    return {"times": times, "block_medians": blocks}


def ratio_interval(a: list, b: list, n: int = 2000, seed: int = 0) -> list:
    """95 % bootstrap interval of median(a) / median(b) over paired block medians."""
    a, b = np.asarray(a), np.asarray(b)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), (n, len(a)))
    r = np.median(a[idx], axis=1) / np.median(b[idx], axis=1)
    return [float(np.percentile(r, 2.5)), float(np.percentile(r, 97.5))]


@click.command()
@click.option("--calls", default=4000, show_default=True, help="Calls per implementation.")
@click.option("--block", default=100, show_default=True, help="Calls per block.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None)
def main(calls, block, json_path):
    from lyrn_runtime.bench import sim_frames

    if P.AREA_BACKEND != "c":
        raise click.ClickException("lyrn_runtime._area is not built: pip install -e . with a C compiler")
    cr = P.CropResize((256, 0, 768, 768), (1280, 768), 128)
    frames, _ = sim_frames(1.0, n=8)
    for f in frames:
        if not np.array_equal(P.preprocess(f, cr), opencv_rgb(f, cr)):
            raise click.ClickException("the C loop and OpenCV disagree on a frame")
    r = interleaved({"c": lambda f: P.preprocess(f, cr), "opencv": lambda f: opencv_rgb(f, cr)},
                    frames, calls, block)
    out = {"crop": list(cr.crop), "full_size": list(cr.full_size), "input_size": cr.input_size,
           "factors": list(P._area_factors(cr.crop[2], cr.crop[3], cr.input_size)), "calls": calls,
           "block": block}
    for k, ts in r["times"].items():
        ms = 1e3 * np.asarray(ts)
        out[k] = {"p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99))}
        click.echo(f"{k:7s} p50 {out[k]['p50_ms']:.3f} ms  p99 {out[k]['p99_ms']:.3f} ms")
    out["ratio_p50"] = out["c"]["p50_ms"] / out["opencv"]["p50_ms"]
    out["ratio_p50_interval"] = ratio_interval(r["block_medians"]["c"], r["block_medians"]["opencv"])
    click.echo(f"c / opencv p50 {out['ratio_p50']:.3f}x  95 % [{out['ratio_p50_interval'][0]:.3f}, "
               f"{out['ratio_p50_interval'][1]:.3f}]")
    if json_path:
        atomic_write_bytes(json_path, (json.dumps(out, indent=2) + "\n").encode())


if __name__ == "__main__":
    main()
