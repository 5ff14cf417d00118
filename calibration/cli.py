"""``lyrn calibrate``: capture (simulator or real UR5) or re-solve a saved capture, write the calibration.

lyrn calibrate --sim [--perturb-seed S] [--views N] [--json out.json] -o calib.json
lyrn calibrate --robot ur-rtde://HOST --camera DEVICE [--save-dir DIR] -o calib.json
lyrn calibrate --from-dir DIR -o calib.json
lyrn calibrate board -o board.png --dpi 300
lyrn calibrate export calib.json --format opencv|camera-info -o calib.yaml
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import click
import numpy as np

from calibration.export import FORMATS, CameraInfoConfig
from calibration.io import CalibrationError, save
from calibration.io import load as load_calibration
from lyrn_runtime.atomic import atomic_write_text

TARGETS = {  # the accuracy targets in the simulator (noise-free rendering)
    "camera_position_mm": 2.0,
    "camera_rotation_deg": 0.1,
    "focal_pct": 0.5,
    "table_height_mm": 1.0,
    "reprojection_rms_px": 0.5,
}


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


def _progress(label: str):
    def wrap(items):
        with click.progressbar(items, label=label, file=sys.stderr, show_pos=True) as bar:
            yield from bar

    return wrap


def _log(msg: str) -> None:
    click.echo(msg, err=True)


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
@click.option("--physics", is_flag=True, help="Simulator: drive moveJ through the physics (slow).")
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
            summary, result = _run_sim(
                board, nom, guess, cfg, perturb_seed, views, table_views, plan_seed, q_list, folder, physics
            )
        elif robot is not None:
            summary, result = _run_robot(
                board, nom, guess, cfg, robot, camera, views, table_views, plan_seed, q_list, folder
            )
        else:
            summary, result = _run_dir(Path(from_dir), cfg)
    except SolveError as e:
        raise click.ClickException(f"calibration failed: {e}") from e
    summary["wall_s"] = round(time.monotonic() - t0, 2)
    if output:
        save(result.calibration, output)
        summary["output"] = str(output)
    _print_summary(summary)
    if json_path:
        atomic_write_text(json_path, json.dumps(summary, indent=2) + "\n")


def _result_summary(result) -> dict:
    c = result.calibration
    return {
        "K": c.K.tolist(),
        "dist": c.dist.tolist(),
        "image_size": list(c.image_size),
        "T_base_cam": c.T_base_cam.tolist(),
        "table_height_m": c.table_height,
        "T_flange_board": result.T_flange_board.tolist(),
        "rms_px": result.rms_px,
        "max_px": c.residuals["max_px"],
        "n_views_used": c.residuals["n_views_used"],
        "dropped_views": result.dropped,
        "std": result.std,
        "table_height_measured": c.residuals["table_height_measured"],
    }


def _solve_views(views, board, image_size, cfg, guess, crop, provenance):
    from calibration.solve import solve

    return solve(
        views, board, image_size, cfg, T_flange_board_guess=guess, crop=crop, provenance=provenance, log=_log
    )


def _run_sim(board, nom, guess, cfg, seed, n_views, n_table, plan_seed, q_list, folder, physics):
    from calibration.board import BoardDetector
    from calibration.capture import (
        CaptureMeta,
        CaptureWriter,
        capture_sim,
        load_q_list,
        make_sim_scene,
        perturb_calibration,
        perturb_pose,
    )
    from calibration.solve import View, errors_vs_truth

    truth = perturb_calibration(nom, seed)
    T_fb_true = perturb_pose(guess, seed)
    folder = folder or Path(tempfile.mkdtemp(prefix="lyrn_calib_sim_"))
    meta = CaptureMeta(board, nom.image_size, nom.crop, guess.tolist(), f"sim (perturb seed {seed})")
    writer = CaptureWriter(folder, meta)
    scene = make_sim_scene(truth)
    try:
        qs = load_q_list(q_list) if q_list else None
        cap = capture_sim(
            scene,
            board,
            T_fb_true,
            nom,
            guess,
            n_views,
            n_table,
            plan_seed,
            qs,
            writer,
            _progress("capture"),
            physics,
        )
    finally:
        scene.close()
    meta.truth = {
        "K": truth.K.tolist(),
        "T_base_cam": cap.T_base_cam_render.tolist(),
        "table_height": truth.table_height,
        "T_flange_board": cap.T_flange_board_true.tolist(),
    }
    writer.meta = meta
    atomic_write_text(folder / "capture.json", json.dumps(meta.to_dict(), indent=2) + "\n")
    det = BoardDetector(board)
    views = [View(n, k, det.detect(img), q) for n, k, img, q in _progress("detect")(cap.images)]
    result = _solve_views(
        views,
        board,
        nom.image_size,
        cfg,
        guess,
        nom.crop,
        {"capture": str(folder), "source_detail": meta.source},
    )
    errors = errors_vs_truth(result, truth, cap.T_flange_board_true)
    summary = {
        "mode": "sim",
        "perturb_seed": seed,
        "capture_dir": str(folder),
        "errors": errors,
        "targets": TARGETS,
        "passed": all(errors[k] <= v for k, v in TARGETS.items()),
        "estimate": _result_summary(result),
        "truth": {
            "K": truth.K.tolist(),
            "T_base_cam": truth.T_base_cam.tolist(),
            "table_height_m": truth.table_height,
            "T_flange_board": cap.T_flange_board_true.tolist(),
        },
    }
    return summary, result


def _run_robot(board, nom, guess, cfg, url, device, n_views, n_table, plan_seed, q_list, folder):
    from calibration.capture import (
        TABLE,
        CaptureMeta,
        CaptureWriter,
        PlanConfig,
        capture_robot,
        load_q_list,
        plan_views,
    )
    from lyrn_runtime.camera import OpenCVCamera  # written by the runtime lane; imported lazily
    from lyrn_runtime.robot import connect

    qs = (
        load_q_list(q_list)
        if q_list
        else plan_views(nom, board, guess, PlanConfig(n_views=n_views, seed=plan_seed))
    )
    folder = folder or Path(tempfile.mkdtemp(prefix="lyrn_calib_"))
    dev = int(device) if str(device).isdigit() else device
    cam = OpenCVCamera(dev)
    conn = connect(url)
    control, receive = (
        conn if isinstance(conn, tuple) else (getattr(conn, "control", conn), getattr(conn, "receive", None))
    )

    def grab() -> np.ndarray:
        for _ in range(3):  # drop buffered frames from before the arm stopped
            frame, _t = cam.read()
        if frame is None:
            raise click.ClickException("the camera returned no frame")
        return frame

    try:
        first = grab()
        meta = CaptureMeta(board, (first.shape[1], first.shape[0]), nom.crop, guess.tolist(), url)
        writer = CaptureWriter(folder, meta)
        _log(f"capturing {len(qs)} views into {folder}; keep clear of the arm")
        capture_robot(
            control,
            grab,
            qs,
            writer,
            settle=lambda: time.sleep(0.5),
            receive=receive,
            progress=_progress("capture"),
        )
        for i in range(n_table):
            click.prompt(
                f"Lay the board flat on the table (position {i + 1}/{n_table}), clear of the arm; "
                "press Enter",
                default="",
                show_default=False,
                err=True,
            )
            writer.add(grab(), TABLE, None)
    finally:
        for obj in (control, cam):
            for m in ("stopScript", "disconnect", "close"):
                if hasattr(obj, m):
                    try:
                        getattr(obj, m)()
                    except Exception:  # noqa: BLE001 - best effort on shutdown
                        pass
                    break
    return _run_dir(folder, cfg, source=url)


def _run_dir(folder: Path, cfg, source: str | None = None):
    from calibration.capture import detect_views, load_capture_dir
    from calibration.solve import errors_vs_truth

    try:
        meta, recs = load_capture_dir(folder)
    except (FileNotFoundError, ValueError, KeyError) as e:
        raise click.ClickException(str(e)) from e
    views = detect_views(meta, recs, _progress("detect"))
    guess = np.asarray(meta.T_flange_board_guess, float) if meta.T_flange_board_guess else None
    result = _solve_views(
        views,
        meta.board,
        meta.image_size,
        cfg,
        guess,
        meta.crop,
        {"capture": str(folder), "source_detail": source or meta.source},
    )
    summary = {"mode": "from-dir", "capture_dir": str(folder), "estimate": _result_summary(result)}
    t = meta.truth
    if t.get("K") and t.get("T_base_cam") and t.get("T_flange_board"):
        from calibration.io import Calibration

        truth = Calibration(
            t["K"],
            np.zeros(5),
            meta.image_size,
            t["T_base_cam"],
            t.get("table_height", 0.0),
            meta.crop or result.calibration.crop,
        )
        errors = errors_vs_truth(result, truth, np.asarray(t["T_flange_board"], float))
        summary.update(errors=errors, targets=TARGETS, passed=all(errors[k] <= v for k, v in TARGETS.items()))
    return summary, result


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
    if not cv2.imwrite(str(output), img, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise click.ClickException(f"cannot write {output}")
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
