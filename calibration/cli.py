"""``lyrn calibrate``: capture (simulator or real UR5) or re-solve a saved capture, write the calibration.

lyrn calibrate --sim [--perturb-seed S] [--views N] [--json out.json] -o calib.json
lyrn calibrate --robot ur-rtde://HOST --camera DEVICE [--save-dir DIR] -o calib.json
lyrn calibrate --from-dir DIR -o calib.json
lyrn calibrate board -o board.png --dpi 300
lyrn calibrate export calib.json --format opencv|camera-info -o calib.yaml
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import click
import numpy as np

from calibration.export import FORMATS, CameraInfoConfig
from calibration.io import CalibrationError, save
from calibration.io import load as load_calibration
from calibration.modes import TARGETS, run_dir, run_robot, run_sim
from lyrn_runtime.atomic import atomic_write_image, atomic_write_text


def _board_options(f):
    opts = [
        click.option("--squares", default="7x5", show_default=True, help="Chessboard squares, COLSxROWS."),
        click.option("--square-size", default=0.030, show_default=True, type=float, help="Square side, m."),
        click.option(
            "--marker-size", default=0.022, show_default=True, type=float, help="ArUco marker side, m."
        ),
        click.option(
            "--dictionary", default="DICT_4X4_50", show_default=True, help="cv2.aruco dictionary name."
        ),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _board(squares: str, square_size: float, marker_size: float, dictionary: str):
    from calibration.board import BoardConfig

    try:
        cols, rows = (int(v) for v in squares.lower().split("x"))
        return BoardConfig((cols, rows), square_size, marker_size, dictionary)
    except ValueError as e:
        raise click.BadParameter(str(e)) from e


@click.group("calibrate", invoke_without_command=True)
@click.option(
    "--sim", is_flag=True, help="Capture in the simulator and report errors against its true camera."
)
@click.option(
    "--perturb-seed",
    default=0,
    show_default=True,
    type=int,
    help="Simulator: seed moving the true camera (a few cm, a few deg) and the board mount.",
)
@click.option(
    "--views",
    default=20,
    show_default=True,
    type=click.IntRange(3, 200),
    help="Number of board-on-flange views to plan.",
)
@click.option(
    "--table-views",
    default=3,
    show_default=True,
    type=click.IntRange(0, 20),
    help="Number of views of the board lying on the table (table height).",
)
@click.option("--robot", default=None, help="Real arm, e.g. ur-rtde://192.168.1.10.")
@click.option("--camera", default=None, help="Real camera: OpenCV device index or path.")
@click.option(
    "--from-dir",
    "from_dir",
    type=click.Path(exists=True, file_okay=False),
    default=None,
    help="Re-solve a saved capture folder (capture.json + view_NNN.png/json).",
)
@click.option(
    "--save-dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Where to save the captured views (default: a new temporary folder).",
)
@click.option(
    "--q-list",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="JSON list of joint configurations (rad) to use instead of the planned ones.",
)
@click.option(
    "--nominal",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Calibration file of the rough camera used for planning (default: the shipped sim camera).",
)
@click.option(
    "--dist-model",
    type=click.Choice(["none", "k1k2", "k1k2p", "full"]),
    default="k1k2",
    show_default=True,
    help="Distortion coefficients to estimate.",
)
@click.option(
    "--fix-intrinsics", is_flag=True, help="Keep calibrateCamera's intrinsics in the joint refinement."
)
@click.option("--plan-seed", default=0, show_default=True, type=int, help="Seed of the view planner.")
@click.option("--physics/--teleport", default=True, show_default=True,
              help="Simulator: drive the views with the simulated controller's moveJ through the physics, as "
              "on the arm (--teleport sets the joints: about half the time, no check of the moves).")
@click.option(
    "-o", "--output", type=click.Path(dir_okay=False), default=None, help="Calibration file to write."
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Summary (errors in mm / deg / % / px, residuals, dropped views) written atomically.",
)
@_board_options
@click.pass_context
def calibrate(
    ctx,
    sim,
    perturb_seed,
    views,
    table_views,
    robot,
    camera,
    from_dir,
    save_dir,
    q_list,
    nominal,
    dist_model,
    fix_intrinsics,
    plan_seed,
    physics,
    output,
    json_path,
    squares,
    square_size,
    marker_size,
    dictionary,
):
    """Calibrate camera intrinsics, camera pose T_base_cam and table height with a ChArUco board on the
    flange (then lying on the table). Exactly one of --sim, --robot/--camera, --from-dir."""
    if ctx.invoked_subcommand is not None:
        return
    if output and json_path and Path(output).resolve() == Path(json_path).resolve():
        raise click.UsageError(
            f"--json and -o/--output both name {output}: the summary would overwrite the calibration; "
            "give two files (e.g. --json out/calib-summary.json -o out/calib.json)"
        )
    modes = sum([bool(sim), robot is not None or camera is not None, from_dir is not None])
    if modes != 1:
        raise click.UsageError("choose exactly one of --sim, --robot URL --camera DEVICE, --from-dir DIR")
    if (robot is None) != (camera is None):
        raise click.UsageError("--robot and --camera go together")
    from calibration.capture import default_T_flange_board
    from calibration.solve import SolveConfig, SolveError

    board = _board(squares, square_size, marker_size, dictionary)
    cfg = SolveConfig(dist_model=dist_model, refine_intrinsics=not fix_intrinsics)
    t0 = time.monotonic()
    try:
        nom = load_calibration(nominal)
    except CalibrationError as e:
        raise click.ClickException(str(e)) from e
    guess = default_T_flange_board(board)
    folder = Path(save_dir) if save_dir else None
    try:
        if sim:
            summary, result = run_sim(
                board, nom, guess, cfg, perturb_seed, views, table_views, plan_seed, q_list, folder, physics
            )
        elif robot is not None:
            summary, result = run_robot(
                board, nom, guess, cfg, robot, camera, views, table_views, plan_seed, q_list, folder
            )
        else:
            summary, result = run_dir(Path(from_dir), cfg)
    except SolveError as e:
        raise click.ClickException(f"calibration failed: {e}") from e
    summary["wall_s"] = round(time.monotonic() - t0, 2)
    if output:
        save(result.calibration, output)
        summary["output"] = str(output)
    _print_summary(summary)
    if json_path:
        atomic_write_text(json_path, json.dumps(summary, indent=2) + "\n")


def _print_summary(s: dict) -> None:
    e = s["estimate"]
    click.echo(
        f"views used: {e['n_views_used']}, dropped: {len(e['dropped_views'])}; "
        f"reprojection RMS {e['rms_px']:.3f} px (max {e['max_px']:.2f} px)"
    )
    T = np.asarray(e["T_base_cam"])
    click.echo(
        f"camera position {np.round(T[:3, 3], 4).tolist()} m, f = {e['K'][0][0]:.1f}/{e['K'][1][1]:.1f} px, "
        f"c = ({e['K'][0][2]:.1f}, {e['K'][1][2]:.1f}) px, table height {e['table_height_m'] * 1e3:.2f} mm"
    )
    if "errors" in s:
        click.echo("errors vs the simulator's truth:")
        for k, v in s["errors"].items():
            tgt = TARGETS.get(k)
            mark = "" if tgt is None else ("  ok" if v <= tgt else f"  ABOVE TARGET {tgt}")
            click.echo(f"  {k:22s} {v:9.4f}{mark}")
    if "output" in s:
        click.echo(f"wrote {s['output']}")


@calibrate.command("board")
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True, help="PNG file to write.")
@click.option(
    "--dpi",
    default=300.0,
    show_default=True,
    type=click.FloatRange(50, 2400),
    help="Print resolution, dots per inch (print at 100 % scale).",
)
@_board_options
def board_cmd(output, dpi, squares, square_size, marker_size, dictionary):
    """Write the printable ChArUco board image (chessboard area plus white margin)."""
    import cv2

    from calibration.board import render_board_dpi

    board = _board(squares, square_size, marker_size, dictionary)
    try:
        img = render_board_dpi(board, dpi)
    except ValueError as e:
        raise click.BadParameter(str(e)) from e
    try:
        atomic_write_image(output, img, (cv2.IMWRITE_PNG_COMPRESSION, 9))
    except OSError as e:
        raise click.ClickException(f"could not write {output}: {e}") from None
    w, h = board.size
    click.echo(
        f"wrote {output}: {img.shape[1]}x{img.shape[0]} px at {dpi:g} dpi; chessboard {w * 1e3:.0f} x "
        f"{h * 1e3:.0f} mm, squares {board.square_size * 1e3:.1f} mm, "
        f"markers {board.marker_size * 1e3:.1f} mm"
    )


@calibrate.command("export")
@click.argument("calibration_file", type=click.Path(dir_okay=False))
@click.option(
    "--format",
    "fmt",
    type=click.Choice(FORMATS),
    required=True,
    help="opencv: cv2.FileStorage YAML (camera_matrix, distortion_coefficients, T_base_cam); "
    "camera-info: ROS camera_info YAML (camera_calibration_parsers layout).",
)
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True, help="YAML file to write.")
@click.option(
    "--camera-name",
    default=CameraInfoConfig.camera_name,
    show_default=True,
    help="camera-info: the camera's ROS name (letters, digits, '_').",
)
def export_cmd(calibration_file, fmt, output, camera_name):
    """Write a calibration JSON (from 'lyrn calibrate') as OpenCV FileStorage or ROS camera_info YAML."""
    from calibration.export import export

    try:
        config = CameraInfoConfig(camera_name)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="'--camera-name'") from e
    try:
        calib = load_calibration(calibration_file)
    except CalibrationError as e:
        raise click.ClickException(str(e)) from e
    export(calib, fmt, output, config)
    click.echo(f"wrote {output} ({fmt})")
