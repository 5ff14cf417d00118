"""Diagnose target dithering: does the followed cluster straddle two mugs?

Reruns Table III trajectories (by index) with a model and, on every frame, looks at the cells of the chosen
cluster on the ground-truth owner map (the same IoC geometry as the labels): how many mugs own them, and
the share of the largest owner. At each target switch (the followed mug changes) a share near 0.5 means
the cluster holds about as many cells of the new mug as of the old one.

    .venv/bin/python benchmarks/cluster_span.py --model exports/lyrn-edge.onnx 94 214 51 [--json out.json]

Closed loop is not bit-reproducible across runs (physics, threads): a rerun can end differently from
the evaluation it comes from.
"""

from __future__ import annotations

import json

import click
import numpy as np


def _frame_stats(follow, cmd) -> dict | None:
    if cmd.chosen is None or cmd.cells.shape[0] == 0:
        return None
    cells = cmd.cells[cmd.labels == cmd.chosen]
    own = follow.owner[cells[:, 0], cells[:, 1]]
    own = own[own >= 0]
    cnt = np.bincount(own) if own.size else np.zeros(1, int)
    return {"owners": int((cnt > 0).sum()), "share": float(cnt.max() / max(cnt.sum(), 1)),
            "clusters": int(cmd.clusters)}


@click.command()
@click.option("--model", type=click.Path(exists=True, dir_okay=False), default="exports/lyrn-edge.onnx",
              show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None)
@click.argument("indices", type=int, nargs=-1, required=True)
def main(model, json_path, indices):
    from lyrn_train import closed_loop as cl

    frames: list = []

    def on_frame(follow, cmd, k, q, t):  # the evaluator's own per-frame identification, plus the statistics
        s = _frame_stats(follow, cmd)
        if s is not None:
            frames.append({**s, "k": k})

    ev = cl.Evaluator(model, False, cl.PROTOCOLS["table3"])
    trs = cl.trajectories(cl.PROTOCOLS["table3"])
    out = []
    for i in indices:
        frames.clear()
        r = ev.run(trs[i], on_frame=on_frame)
        ks = [f["k"] for f in frames]
        sw = [j for j in range(1, len(ks)) if None not in (ks[j], ks[j - 1]) and ks[j] != ks[j - 1]]
        row = {
            "index": i, "n_mugs": r.n_mugs, "success": r.success, "status": r.status,
            "switches": len(sw), "frames": len(frames),
            "frac_frames_cluster_on_2plus_mugs": float(np.mean([f["owners"] > 1 for f in frames])),
            "share_at_switches_median": (
                float(np.median([frames[j]["share"] for j in sw])) if sw else None
            ),
            "share_median": float(np.median([f["share"] for f in frames])),
            "clusters_per_frame_median": float(np.median([f["clusters"] for f in frames])),
        }
        out.append(row)
        at_sw = row["share_at_switches_median"]
        at_sw = "-" if at_sw is None else f"{at_sw:.2f}"
        click.echo(
            f"#{i} ({r.n_mugs} mugs) {'success' if r.success else r.status}: {len(sw)} switches; chosen "
            f"cluster on >= 2 mugs in {100 * row['frac_frames_cluster_on_2plus_mugs']:.0f} % of frames; "
            f"largest owner's share median {row['share_median']:.2f}, at switches {at_sw}; "
            f"{row['clusters_per_frame_median']:.0f} clusters per frame"
        )
    if json_path:
        from calibration.io import atomic_write_text

        atomic_write_text(json_path, json.dumps({"model": model, "trajectories": out}, indent=1))


if __name__ == "__main__":
    main()
