"""``lyrn sim``: a snapshot of a scene and the ground-truth (oracle) grasp check."""

from __future__ import annotations

import json

import click
import numpy as np


@click.group(help="Simulator tools: snapshots and oracle grasp checks.")
def sim():
    pass


def _seconds(t: float | None) -> str:
    """``"4.63 s"`` (two decimals), ``"n/a"`` for None."""
    return "n/a" if t is None else f"{t:.2f} s"


@sim.command(help="Render the camera view (crop region drawn) and an overview side by side.")
@click.option("--mugs", type=click.IntRange(1, 4), default=3, show_default=True, help="Number of mugs.")
@click.option("--clutter", type=click.IntRange(0, 6), default=None, help="Distractors (default: random 0-6).")
@click.option("--seed", type=int, default=0, show_default=True, help="Scene seed.")
@click.option(
    "--scale",
    type=click.FloatRange(0.1, 1.0),
    default=1.0,
    show_default=True,
    help="Render scale of the calibrated frame.",
)
@click.option(
    "--calibration",
    "calib_path",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Calibration JSON (default: the shipped simulated lab camera).",
)
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False),
    default="scene.png",
    show_default=True,
    help="Output PNG.",
)
def snapshot(mugs, clutter, seed, scale, calib_path, output):
    import cv2

    from lyrn_runtime.calibration_file import load
    from lyrn_runtime.sim.overview import overview_image
    from lyrn_runtime.sim.scene import SimScene

    scene = SimScene(calib=load(calib_path) if calib_path else None)
    scene.reset(seed, n_mugs=mugs, n_clutter=clutter)
    frame = scene.render(scale)
    s = frame.shape[1] / scene.calib.image_size[0]
    x0, y0, w, h = scene.calib.crop
    cv2.rectangle(
        frame,
        (int(x0 * s), int(y0 * s)),
        (int((x0 + w) * s) - 1, int((y0 + h) * s) - 1),
        (0, 255, 255),
        max(1, int(3 * s)),
    )
    for G in scene.mug_goals():  # goal origins, projected with the calibration
        u, v = scene.calib.project(G[:3, 3][None], undistorted=True)[0] * s  # rendered as a pinhole
        cv2.drawMarker(
            frame, (int(round(u)), int(round(v))), (0, 0, 255), cv2.MARKER_CROSS, max(6, int(20 * s)), 2
        )
    over = overview_image(scene, (int(frame.shape[0] * 4 / 3), frame.shape[0]))
    cv2.putText(
        frame, f"camera (seed {seed}, crop)", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (0, 255, 255), 2
    )
    cv2.putText(over, "overview", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (0, 255, 255), 2)
    from lyrn_runtime.atomic import atomic_write_image

    try:
        atomic_write_image(output, np.hstack([frame, over]))  # creates out/ on a fresh clone
    except OSError as e:
        raise click.ClickException(f"could not write {output}: {e}") from None
    click.echo(f"wrote {output}: {len(scene.active_mugs)} mugs, {len(scene.active_clutter)} distractors")
    scene.close()


@sim.command("grasp-check", help="Oracle cLf reach + inner grasp + 10 cm lift in random scenes.")
@click.option(
    "--trials", type=click.IntRange(1, 10000), default=10, show_default=True, help="Number of scenes."
)
@click.option(
    "--seed", type=int, default=0, show_default=True, help="First scene seed (trial i uses seed+i)."
)
@click.option(
    "--frequency",
    type=click.Choice(["500", "125"]),
    default="500",
    show_default=True,
    help="Control frequency, Hz.",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Write the summary (SI units) here, atomically.",
)
def grasp_check(trials, seed, frequency, json_path):
    from lyrn_runtime.atomic import atomic_write_text
    from lyrn_runtime.sim.oracle import GraspConfig, grasp_trial
    from lyrn_runtime.sim.scene import SimScene

    cfg = GraspConfig(frequency=float(frequency))
    scene = SimScene()
    results = []
    with click.progressbar(range(trials), label="grasp trials") as bar:
        for i in bar:
            results.append(grasp_trial(scene, seed + i, cfg))
    scene.close()
    n_ok = sum(r.success for r in results)
    t_conv = [r.time_to_converge for r in results if r.reached]
    summary = {
        "trials": trials,
        "successes": n_ok,
        "success_rate": n_ok / trials,
        "reached": sum(r.reached for r in results),
        "time_to_converge_s": {
            "median": float(np.median(t_conv)) if t_conv else None,
            "max": float(np.max(t_conv)) if t_conv else None,
        },
        "protective_stops": sum(r.protective_stops for r in results),
        "frequency_hz": float(frequency),
        "seed": seed,
        "results": [r.to_dict() for r in results],
    }
    click.echo(
        f"successes {n_ok}/{trials} ({100 * n_ok / trials:.0f}%), reached {summary['reached']}, "
        f"median time to converge {_seconds(summary['time_to_converge_s']['median'])}, "
        f"protective stops {summary['protective_stops']}"
    )
    if json_path:
        atomic_write_text(json_path, json.dumps(summary, indent=2) + "\n")
