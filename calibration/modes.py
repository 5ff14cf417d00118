"""The three ways ``lyrn calibrate`` gets a calibration, each returning ``(summary, SolveResult)``: a
capture in the simulator scored against its true camera (``run_sim``), a capture on the real arm
(``run_robot``) and a saved capture folder (``run_dir``). Progress and log lines go to stderr."""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.atomic import atomic_write_text

TARGETS = {  # accuracy targets of a simulated calibration (noise-free rendering)
    "camera_position_mm": 2.0,
    "camera_rotation_deg": 0.1,
    "focal_pct": 0.5,
    "table_height_mm": 1.0,
    "reprojection_rms_px": 0.5,
}


def _progress(label: str):
    def wrap(items):
        with click.progressbar(items, label=label, file=sys.stderr, show_pos=True) as bar:
            yield from bar

    return wrap


def _log(msg: str) -> None:
    click.echo(msg, err=True)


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


def run_sim(board, nom, guess, cfg, seed, n_views, n_table, plan_seed, q_list, folder, physics):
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


def run_robot(board, nom, guess, cfg, url, device, n_views, n_table, plan_seed, q_list, folder):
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

    from calibration.planning import first_unsafe_move

    cfg_plan = PlanConfig()
    q_now = None if receive is None else np.asarray(receive.getActualQ(), float)
    bad = first_unsafe_move(q_now, qs, guess, board, nom.table_height + cfg_plan.min_path_z,
                            cfg_plan.path_samples)
    if bad is not None:
        for obj in (control, cam):
            for m in ("stopScript", "disconnect", "close"):
                if hasattr(obj, m):
                    getattr(obj, m)()
        where = "from the arm's present pose" if bad == 0 else f"from view {bad - 1}"
        raise click.ClickException(
            f"the move to view {bad} ({where}) would sweep the arm or the board within "
            f"{cfg_plan.min_path_z * 100:.0f} cm of the table: nothing moved; jog the arm up (e.g. to "
            "home) or fix the --q-list"
        )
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
    return run_dir(folder, cfg, source=url)


def run_dir(folder: Path, cfg, source: str | None = None):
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
