"""Which object each kept cluster lies on, and its IoC, early in the reaches of a look-alike shift.

Runs the first N trajectories of ``--protocol`` (default ``dev``) under the ``lookalikes`` shift for the
first ``--seconds`` of each reach and, every ``--every`` frames, assigns each cluster of the policy's kept
cells to the nearest projected object centre (a mug, a look-alike, or none within 2 cells) and records its
mean and max IoC, its cell count and mean V, and whether it is the followed one. Prints the IoC
percentiles on mugs and on look-alikes, the followed cluster's object, and per look-alike kind; writes the
rows to ``--json``. It is how the card's "IoC does not separate look-alikes" was measured:

    .venv/bin/python benchmarks/lookalike_clusters.py exports/lyrn-edge.onnx --trajectories 40 \\
        --json out/lookalike-clusters.json
"""

from __future__ import annotations

import collections
import json
from pathlib import Path

import click
import numpy as np

from calibration.io import atomic_write_bytes
from lyrn_runtime.preprocess import preprocess
from lyrn_train import closed_loop as cl
from lyrn_train.shifts import get_shift


class _Enough(Exception):
    """Ends a reach after the analysed window (the loop stops the arm on it)."""


def object_cells(scene, cr, cell_px: float) -> list[tuple[str, np.ndarray]]:
    """``[(label, (row, col) in grid cells)]`` of every mug (``mug``) and added object
    (``lookalike:<kind>[+handle]``), their centres projected through the rendering camera."""
    cam = scene.camera
    T = cam.calib.T_base_cam if cam.T_base_cam is None else cam.T_base_cam
    Ti = np.linalg.inv(T)
    pts = [("mug", Tm[:3, 3] + np.array([0.0, 0.0, 0.05])) for Tm in scene.mug_poses()]
    for o in scene.objects.values():
        pos, _ = scene.p.getBasePositionAndOrientation(o.body, physicsClientId=scene.client)
        pts.append((f"lookalike:{o.kind}{'+handle' if o.handle else ''}", np.asarray(pos, float)))
    out = []
    for label, p in pts:
        pc = Ti[:3, :3] @ p + Ti[:3, 3]
        uv = (cam.calib.K @ (pc / pc[2]))[:2]
        xy = cr.full_to_input(uv[None])[0] / cell_px
        out.append((label, np.array([xy[1], xy[0]])))
    return out


def _pct(rows: list[dict], key: str) -> str:
    return " / ".join(f"{v:.3g}" for v in np.percentile([r[key] for r in rows], [10, 50, 90]))


@click.command()
@click.argument("model", type=click.Path(exists=True, dir_okay=False))
@click.option("--protocol", type=click.Choice(sorted(cl.PROTOCOLS)), default="dev", show_default=True)
@click.option("--trajectories", type=click.IntRange(1), default=40, show_default=True)
@click.option("--seconds", type=click.FloatRange(0.1), default=2.0, show_default=True)
@click.option("--every", type=click.IntRange(1), default=5, show_default=True, help="frames between samples")
@click.option("--control", "control_kv", multiple=True, metavar="FIELD=VALUE",
              help="Override a ControlConfig field as in 'lyrn evaluate', e.g. --control ioc_power=2.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None)
def main(model, protocol, trajectories, seconds, every, control_kv, json_path):
    cfg = get_shift("lookalikes").protocol(cl.PROTOCOLS[protocol])
    control = cl.parse_control_overrides(control_kv)
    ev = cl.Evaluator(model, False, cfg, control=control or None)
    cr, meta = ev.policy.crop_resize, ev.policy.meta
    cell_px = meta.input_size / meta.grid
    rows: list[dict] = []
    trs = cl.trajectories(cfg)[:trajectories]
    with click.progressbar(trs, label="trajectories") as bar:
        for tr in bar:
            def on_frame(follow, cmd, k, q, t, tr=tr):
                if t > seconds:
                    raise _Enough
                if int(round(t / 0.02)) % every or len(cmd.cells) == 0:
                    return
                sc = follow.scene
                ioc, V, _ = ev.policy.infer(preprocess(sc.camera.read()[0], cr), q)
                objs = object_cells(sc, cr, cell_px)
                for lab in np.unique(cmd.labels):
                    cells = cmd.cells[cmd.labels == lab]
                    d = [float(np.linalg.norm(cells.mean(axis=0) - c)) for _, c in objs]
                    j = int(np.argmin(d)) if d else -1
                    iv = ioc[cells[:, 0], cells[:, 1]]
                    rows.append(dict(trajectory=tr.index, n_mugs=tr.n_mugs, t=round(t, 2),
                                     on=objs[j][0] if j >= 0 and d[j] < 2.0 else "none",
                                     followed=bool(lab == cmd.chosen), cells=int(len(cells)),
                                     ioc_mean=float(iv.mean()), ioc_max=float(iv.max()),
                                     V=float(V[cells[:, 0], cells[:, 1]].mean())))
            ev.run(tr, on_frame=on_frame)
    groups = collections.defaultdict(list)
    for r in rows:
        groups[r["on"].split(":")[0]].append(r)
    for name in ("mug", "lookalike", "none"):
        g = groups.get(name, [])
        if g:
            n_followed = sum(r["followed"] for r in g)
            click.echo(f"{name}: {len(g)} clusters, {n_followed} followed; IoC mean p10/50/90 "
                       f"{_pct(g, 'ioc_mean')}, IoC max {_pct(g, 'ioc_max')}, cells {_pct(g, 'cells')}")
    kinds = collections.defaultdict(list)
    for r in groups.get("lookalike", []):
        kinds[r["on"]].append(r)
    for kind, g in sorted(kinds.items()):
        click.echo(f"  {kind}: {len(g)} clusters, {sum(r['followed'] for r in g)} followed, median IoC mean "
                   f"{np.median([r['ioc_mean'] for r in g]):.3f}")
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        doc = {"model": model, "protocol": protocol, "control_overrides": control, "rows": rows}
        atomic_write_bytes(json_path, json.dumps(doc).encode())
        click.echo(f"wrote {json_path}")


if __name__ == "__main__":
    main()
