"""Per-frame trace of one closed-loop trajectory, to see why it failed (or how it recovered).

Reruns trajectory INDEX of a protocol (default ``dynamic``) and prints, every 25 frames (0.5 s): the
followed mug, V_hat against the true cLf value of that mug, |u_hat| against the cLf's |u| (max over
joints, rad/s), the command's max |qd|, the tcp's lateral and axial offset from the goal (m, goal frame),
the simulator's contact list and the blocked-motion recovery phase. It is how the card's "contact
stalls" were found. ``--control`` overrides ControlConfig fields as in ``lyrn evaluate``; ``--png`` with
``--at`` writes a strip of annotated camera frames (kept cells by cluster, the followed cluster bold) at
those robot times:

    .venv/bin/python benchmarks/dynamic_trace.py exports/lyrn-edge.onnx 16 --protocol dynamic \\
        --png out/trace16.png --at 1.0,1.5,2.0,2.6,3.5,6.0

Closed loop is not bit-reproducible across runs (physics, threads): a rerun can end differently from
the evaluation it comes from.
"""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from calibration.io import atomic_write_bytes
from lyrn_runtime.kinematics import forward_kinematics
from lyrn_runtime.lyapunov import clf_control
from lyrn_runtime.policy import recovery_phase
from lyrn_train import closed_loop as cl
from lyrn_train.shifts import SHIFTS, get_shift

PNG_SCALE = 0.4  # of the calibrated camera size, for the strip


def _strip(panels: list[np.ndarray]) -> np.ndarray:
    """Panels side by side, two rows when there are more than three."""
    if len(panels) <= 3:
        return np.hstack(panels)
    half = (len(panels) + 1) // 2
    rows = [panels[:half], panels[half:]]
    rows[1] = rows[1] + [np.zeros_like(panels[0])] * (half - len(rows[1]))
    return np.vstack([np.hstack(r) for r in rows])


@click.command()
@click.argument("model", type=click.Path(exists=True, dir_okay=False))
@click.argument("index", type=int)
@click.option("--protocol", type=click.Choice(sorted(cl.PROTOCOLS)), default="dynamic", show_default=True)
@click.option("--shift", "shift_name", type=click.Choice(sorted(SHIFTS)), default=None,
              help="a shift of lyrn_train.shifts (its own scenes)")
@click.option("--control", "control_kv", multiple=True, metavar="FIELD=VALUE")
@click.option("--every", type=click.IntRange(1), default=25, show_default=True,
              help="print every N-th frame (50 Hz)")
@click.option("--png", type=click.Path(dir_okay=False), default=None, help="write a strip of frames here")
@click.option("--at", default="", help="comma-separated robot times (s) of the strip's frames")
def main(model, index, protocol, shift_name, control_kv, every, png, at):
    import cv2

    from lyrn_runtime.run import VideoOverlay

    times = [float(x) for x in at.split(",") if x.strip()]
    if png and not times:
        raise click.UsageError("--png needs --at T1,T2,...")
    control = cl.parse_control_overrides(control_kv) or None
    cfg = cl.PROTOCOLS[protocol]
    if shift_name is not None:
        try:
            cfg = get_shift(shift_name).protocol(cfg)
        except ValueError as e:
            raise click.UsageError(f"--shift: {e}") from None
    ev = cl.Evaluator(model, False, cfg, control=control)
    tcp = ev.policy.T_flange_tcp
    cal = ev.scene.camera.calib
    overlay = VideoOverlay(ev.policy.crop_resize.crop, cal.image_size, ev.policy.meta.grid)
    rows: list[dict] = []
    pending = sorted(times)

    def on_frame(follow, cmd, k, q, t):
        sc = follow.scene
        row = {"t": round(sc.time, 2), "k": k, "status": cmd.status, "V_hat": cmd.clf,
               "qd": float(np.abs(cmd.qd).max()), "clusters": cmd.clusters, "cells": cmd.n_cells}
        if k is not None:
            goal = sc.mug_goals()[k]
            V, u = clf_control(q, goal, tcp=tcp)
            T = forward_kinematics(q, tcp)
            e = goal[:3, :3].T @ (T[:3, 3] - goal[:3, 3])  # tcp in the goal frame, m
            row.update(V=float(V), u=float(np.abs(u).max()),
                       u_hat=None if cmd.u_hat is None else float(np.abs(cmd.u_hat).max()),
                       lateral=float(np.hypot(e[0], e[1])), axial=float(e[2]), contacts=sc.collisions())
        phase = recovery_phase(cmd)
        if phase is not None:
            row["recovery"] = phase
        rows.append(row)
        if pending and sc.time >= pending[0] - 1e-6:
            pending.pop(0)
            overlay(sc.camera.render(scale=PNG_SCALE), cmd, q, sc.time)

    r = ev.run(cl.trajectories(cfg)[index], on_frame=on_frame)
    where = protocol if shift_name is None else f"{protocol}, shift {shift_name}"
    click.echo(f"trajectory {index} ({where}): success={r.success} status={r.status} "
               f"error={r.pos_error_m} m, {r.recoveries} recoveries")
    for row in rows[::every]:
        click.echo({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()})
    if png and overlay.frames:
        Path(png).parent.mkdir(parents=True, exist_ok=True)
        ok, buf = cv2.imencode(".png", _strip(overlay.frames))
        if not ok:
            raise click.ClickException(f"OpenCV cannot encode {png}")
        atomic_write_bytes(png, buf.tobytes())
        click.echo(f"wrote {png} ({len(overlay.frames)} frames)")


if __name__ == "__main__":
    main()
