"""Capture of calibration views on an arm: drive ``moveJ`` through planned or given joint configurations,
grab a frame at each and save it with the measured joint angles.

The parts of a capture live beside it and are importable from here: view planning (``planning``), the
capture folder (``capture_dir``: ``capture.json`` + ``view_NNN.png/json``, re-solved by
``lyrn calibrate --from-dir DIR``) and the simulated rig (``sim_rig``: the board on the flange of a
``SimScene``, then lying on the table).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from calibration.capture_dir import CaptureMeta, CaptureWriter, detect_views, load_capture_dir
from calibration.planning import PlanConfig, default_T_flange_board, plan_views, table_board_poses
from calibration.sim_rig import (
    Q_PARK,
    SimBoard,
    SimCapture,
    capture_sim,
    make_sim_scene,
    perturb_calibration,
    perturb_pose,
    sim_control,
)
from calibration.views import FLANGE, TABLE


def capture_robot(
    control,
    grab: Callable[[], np.ndarray],
    qs: list[np.ndarray],
    writer: CaptureWriter | None = None,
    speed: float = 0.5,
    acceleration: float = 0.8,
    settle: Callable[[], None] | None = None,
    receive=None,
    progress=None,
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Drive ``control.moveJ`` through ``qs`` (rad), grab a frame at each, save it. Returns
    ``[(name, image, q_measured)]``; ``q_measured`` is ``receive.getActualQ()`` when given."""
    out = []
    for i, q in enumerate(progress(qs) if progress else qs):
        ok = control.moveJ([float(v) for v in q], speed, acceleration)
        if ok is False:
            raise RuntimeError(f"moveJ to view {i} failed: {np.round(q, 3).tolist()}")
        if settle:
            settle()
        q_meas = np.asarray(receive.getActualQ(), float) if receive is not None else np.asarray(q, float)
        img = grab()
        name = writer.add(img, FLANGE, q_meas) if writer else f"view_{i:03d}"
        out.append((name, img, q_meas))
    return out


def load_q_list(path: str | Path) -> list[np.ndarray]:
    """A user-given list of joint configurations: JSON list of 6-vectors (rad)."""
    data = json.loads(Path(path).read_text())
    qs = [np.asarray(q, float) for q in data]
    for i, q in enumerate(qs):
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"{path}: entry {i} must be 6 finite joint angles (rad), got {data[i]!r}")
    return qs


__all__ = [
    "FLANGE",
    "Q_PARK",
    "TABLE",
    "CaptureMeta",
    "CaptureWriter",
    "PlanConfig",
    "SimBoard",
    "SimCapture",
    "capture_robot",
    "capture_sim",
    "default_T_flange_board",
    "detect_views",
    "load_capture_dir",
    "load_q_list",
    "make_sim_scene",
    "perturb_calibration",
    "perturb_pose",
    "plan_views",
    "sim_control",
    "table_board_poses",
]
