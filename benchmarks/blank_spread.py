"""Grey-level spread of the network images a policy sees: the margin of the blank-frame rule.

``ControlConfig.blank_std`` calls a network image (S_in, S_in, 3) uint8 blank when the standard deviation
of ``rgb[::4, ::4]`` is below it. This runs the first ``--trajectories`` of ``--protocol`` plain and under
each shift for the first ``--seconds`` of each reach and records that deviation on every frame the policy
is given (after the shift's camera, light and occluders), then prints per stream the minimum and the
percentiles, and the black, uniform-noise and flat-grey references. The default is the ``dev`` streams,
the scenes settings are chosen on:

    .venv/bin/python benchmarks/blank_spread.py exports/lyrn-edge.onnx --json out/blank-spread.json
"""

from __future__ import annotations

import json

import click
import numpy as np

from calibration.io import atomic_write_bytes
from lyrn_runtime.preprocess import preprocess
from lyrn_train import closed_loop as cl
from lyrn_train.sampling import PURPOSE_SHIFTS
from lyrn_train.shifts import get_shift


class _Enough(Exception):
    """Ends a reach after the analysed window (the loop stops the arm on it)."""


def spread(rgb: np.ndarray) -> float:
    """The blank-frame rule's statistic of a network image ``rgb`` (S_in, S_in, 3) uint8: grey levels."""
    return float(rgb[::4, ::4].std())


def stream_spreads(model: str, protocol: str, shift: str | None, trajectories: int, seconds: float) -> list:
    """Per trajectory, the spreads of the network images of its first ``seconds`` (s)."""
    cfg = cl.PROTOCOLS[protocol]
    if shift is not None:
        cfg = get_shift(shift).protocol(cfg)
    ev = cl.Evaluator(model, False, cfg)
    seen: list[float] = []
    blank = ev.policy._blank

    def recording(rgb, dt):  # the image the rule reads, after every shift's camera wrapper
        seen.append(spread(rgb))
        return blank(rgb, dt)

    ev.policy._blank = recording
    out = []
    for tr in cl.trajectories(cfg)[:trajectories]:
        seen.clear()

        def on_frame(follow, cmd, k, q, t):
            if t > seconds:
                raise _Enough

        ev.run(tr, on_frame=on_frame)
        out.append([round(v, 2) for v in seen])
    return out


@click.command()
@click.argument("model", type=click.Path(exists=True, dir_okay=False))
@click.option("--protocol", type=click.Choice(["dev", "table3"]), default="dev", show_default=True)
@click.option("--trajectories", type=click.IntRange(1), default=20, show_default=True)
@click.option("--seconds", type=click.FloatRange(0.02), default=1.0, show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None)
def main(model, protocol, trajectories, seconds, json_path):
    streams = [None] + sorted(s for s, purposes in PURPOSE_SHIFTS.items() if protocol in purposes)
    rows = {}
    with click.progressbar(streams, label="streams") as bar:
        for shift in bar:
            rows[shift or "plain"] = stream_spreads(model, protocol, shift, trajectories, seconds)
    click.echo("")
    for name, per_tr in rows.items():
        v = np.concatenate([np.asarray(s, float) for s in per_tr])
        p = np.percentile(v, [1, 50])
        click.echo(f"{name:13s} {len(v):5d} frames: min {v.min():6.2f}, p1 {p[0]:6.2f}, median {p[1]:6.2f} "
                   "grey levels")
    rng = np.random.default_rng(0)
    cr = cl.Evaluator(model, False, cl.PROTOCOLS[protocol]).policy.crop_resize
    W, H = cr.full_size
    refs = {"black": spread(preprocess(np.zeros((H, W, 3), np.uint8), cr)),
            "grey 128": spread(preprocess(np.full((H, W, 3), 128, np.uint8), cr)),
            "uniform noise": spread(preprocess(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), cr))}
    for name, v in refs.items():
        click.echo(f"{name:13s} {v:6.2f} grey levels")
    if json_path:
        doc = {"model": model, "protocol": protocol, "trajectories": trajectories, "seconds": seconds,
               "streams": rows, "references": refs}
        atomic_write_bytes(json_path, json.dumps(doc).encode())
        click.echo(f"wrote {json_path}")


if __name__ == "__main__":
    main()
