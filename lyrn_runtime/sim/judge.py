"""The simulator's grasp judge: did the gripper really pick the mug up?

Success needs the reach to converge (``LoopResult.status == "converged"``), the grasp sequence to complete
(``LoopResult.grasped``: the fingers spread in the cavity, the lift and the loop's hold done), and then, at
every sample of the judge's own hold window (``JudgeConfig.hold_time`` of simulated time after the loop's
hold, the arm at rest and the fingers still driven open, sampled every ``sample_period``), the followed mug
(``LoopResult.reach["mug"]``, the mug nearest the tcp at the end of the reach) must be

- lifted: its bottom at least ``min_lift`` above the table;
- held by the fingers: PyBullet contact points (closer than ``contact_distance``) between the mug and
  *both* finger links, so a mug carried on the palm or the wrist, or hooked on one finger, fails;
- upright: its axis within ``max_tilt_deg`` of the vertical.

The loop exposes no hook during its own hold, so the judge samples its own window instead; a window of
zero seconds judges one sample, the state at the end of the loop. ``judge_grasp`` returns the details as a
JSON-ready dict (keys in its docstring) with the failures as ``JudgeFailure`` values.

A scene without a mug has nothing to grasp: there success is that the arm does not move
(``judge_no_motion``): after a grace window of ``NoMotionConfig.grace`` s no joint-speed command above
``max_speed`` and every frame reported ``no_target``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from enum import Enum

import numpy as np

from lyrn_runtime.loop import LoopResult
from lyrn_runtime.sim.gripper import FINGER_NAMES


class JudgeFailure(str, Enum):
    """Why a grasp failed (several may hold at once)."""

    NO_MUG = "no_mug"  # the reach recorded no followed mug (no final configuration)
    NOT_CONVERGED = "not_converged"  # the reach ended in a timeout, a stop or an error
    NOT_GRASPED = "not_grasped"  # the grasp sequence (open, lift, hold) did not complete
    NOT_LIFTED = "not_lifted"  # the mug's bottom below min_lift above the table at some sample
    NOT_HELD = "not_held"  # at some sample, at least one finger does not touch the mug
    TILTED = "tilted"  # the mug's axis more than max_tilt_deg from the vertical at some sample
    MOVED = "moved"  # no mug in the scene, yet a command above NoMotionConfig.max_speed after the grace
    TARGET_REPORTED = "target_reported"  # no mug in the scene, yet a frame after the grace not no_target

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class JudgeConfig:
    """Thresholds of the grasp judge (metres, degrees, seconds).

    ``max_tilt_deg`` = 20: a mug (inner radius 0.040 m) filled to 1.5 cm below its rim spills past
    atan(0.015 / 0.040) = 20.6 deg; held in the paper's inner grasp the mug tilts at most 0.5 deg in the
    oracle's grasps and 11.8 deg in edge-dagger4's (the first 40 Table III trajectories), so 20 deg passes
    every one of those with a margin. ``min_lift`` = 5 cm of the 10 cm lift, the paper's success criterion.
    ``contact_distance``: a finger touches the mug when a contact point is closer than this (a pressing
    finger sits at about -1e-5 m; the solver's speculative points lie 0.1-1 mm apart)."""

    min_lift: float = 0.05  # m, mug bottom above the table
    max_tilt_deg: float = 20.0  # deg, mug axis from the vertical
    hold_time: float = 0.5  # s of simulated time sampled after the loop's hold (0: the end state only)
    sample_period: float = 0.02  # s between samples (the camera's 50 Hz)
    contact_distance: float = 5e-5  # m

    def __post_init__(self):
        checks = [
            ("min_lift", self.min_lift, 1e-3, 0.3, "m"),
            ("max_tilt_deg", self.max_tilt_deg, 0.0, 90.0, "deg"),
            ("hold_time", self.hold_time, 0.0, 10.0, "s"),
            ("sample_period", self.sample_period, 1e-3, 1.0, "s"),
            ("contact_distance", self.contact_distance, 0.0, 5e-3, "m"),
        ]
        for name, v, lo, hi, unit in checks:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo <= float(v) <= hi):
                raise ValueError(f"JudgeConfig.{name} must be in [{lo}, {hi}] {unit}, got {v!r}")


@dataclass(frozen=True)
class NoMotionConfig:
    """The no-motion judge of a scene without a mug (rad/s, seconds): after ``grace`` s from the start of
    the reach, no speedJ command with a joint above ``max_speed`` and no frame whose status is not
    ``no_target``. The grace covers the first frames, before the policy's evidence rule has seen enough."""

    max_speed: float = 0.05  # rad/s, largest joint-speed command allowed after the grace
    grace: float = 0.2  # s from the start of the reach

    def __post_init__(self):
        if not (0.0 <= self.max_speed <= 1.0):
            raise ValueError(f"NoMotionConfig.max_speed must be in [0, 1] rad/s, got {self.max_speed}")
        if not (0.0 <= self.grace <= 5.0):
            raise ValueError(f"NoMotionConfig.grace must be in [0, 5] s, got {self.grace}")


def judge_no_motion(res: LoopResult, commands, config: NoMotionConfig | None = None) -> dict:
    """Judge a run on a scene without a mug. ``commands``: ``(t, qd (6,))`` of every speedJ sent, t in s
    from the start of the reach; the frames' statuses come from ``res.trace_t`` / ``res.trace_status``.
    Returns ``success``, ``max_speed`` (rad/s, largest |qd| joint after the grace), ``moving_commands``
    and ``target_frames`` (commands above the bound, frames not ``no_target``, after the grace),
    ``longest_target_run`` (the most consecutive frames not ``no_target``, from the start),
    ``first_motion_s`` (time of the first such command or None), ``frames_judged``, ``status`` (the loop's),
    ``failures`` (``JudgeFailure`` values) and ``config``."""
    cfg = config or NoMotionConfig()
    late = [float(np.max(np.abs(np.nan_to_num(np.asarray(qd, float))))) if len(qd) else 0.0
            for t, qd in commands if t >= cfg.grace]
    moving = [t for t, qd in commands if t >= cfg.grace and len(qd)
              and np.max(np.abs(np.nan_to_num(np.asarray(qd, float)))) > cfg.max_speed]
    judged = [s for t, s in zip(res.trace_t, res.trace_status, strict=True) if t >= cfg.grace]
    target = sum(str(s) != "no_target" for s in judged)
    run = longest = 0  # the longest stretch of consecutive frames with a target, grace included
    for s in res.trace_status:
        run = run + 1 if str(s) != "no_target" else 0
        longest = max(longest, run)
    failures = []
    if moving or res.grasped:
        failures.append(JudgeFailure.MOVED)
    if target:
        failures.append(JudgeFailure.TARGET_REPORTED)
    return {
        "success": not failures,
        "max_speed": max(late, default=0.0),
        "moving_commands": len(moving),
        "first_motion_s": min(moving) if moving else None,
        "target_frames": int(target),
        "longest_target_run": int(longest),
        "frames_judged": len(judged),
        "status": str(res.status),
        "failures": [str(f) for f in failures],
        "config": asdict(cfg),
    }


def mug_state(scene, i: int, table_height: float, contact_distance: float) -> dict:
    """One sample of mug ``i``: bottom height above the table (m), tilt of its axis from the vertical (deg),
    touching contact points per finger link, and the other robot links touching it. Contacts are those of
    the last physics step or collision pass (``judge_grasp`` runs a pass before its first sample)."""
    p, c, robot = scene.p, scene.client, scene.robot_id
    T = scene.mug_poses()[i]
    fingers = dict(zip(scene.finger_joints, FINGER_NAMES, strict=True))
    names = {link: name for name, link in scene.links.items()}
    per_finger = dict.fromkeys(FINGER_NAMES, 0)
    others: set[str] = set()
    for pt in p.getContactPoints(scene.active_mugs[i], robot, physicsClientId=c):
        if pt[8] > contact_distance:
            continue
        link = pt[4]
        if link in fingers:
            per_finger[fingers[link]] += 1
        else:
            others.add(names.get(link, "base_link"))
    return {
        "height_m": float(T[2, 3] - table_height),
        "tilt_deg": float(np.degrees(np.arccos(np.clip(T[2, 2], -1.0, 1.0)))),
        "contacts": per_finger,
        "other_links": sorted(others),
    }


def judge_grasp(scene, res: LoopResult, table_height: float, config: JudgeConfig | None = None) -> dict:
    """Judge one loop result on the simulator's state (see the module docstring).

    Returns ``success``, the reach errors of ``res.reach`` (``mug``, ``pos_error_m``, ``axis_error_deg``),
    ``mug_height_m`` (bottom above the table at the end of the loop, before the window: what a height-only
    judge reads), ``final_height_m`` (at the end of the window), ``min_height_m`` and
    ``max_tilt_deg`` over the window, ``contacts`` (per finger link, the fewest touching contact points
    over the window), ``other_links`` (robot links other than the fingers that touched the mug),
    ``samples``, ``hold_s`` (the window sampled) and ``failures`` (``JudgeFailure`` values, empty on
    success). Without the grasp sequence the window is not run: one sample of the current state."""
    cfg = config or JudgeConfig()
    out: dict = {"success": False, **(res.reach or {})}
    failures = []
    if str(res.status) != "converged":
        failures.append(JudgeFailure.NOT_CONVERGED)
    if not res.grasped:
        failures.append(JudgeFailure.NOT_GRASPED)
    i = out.get("mug")
    if i is None or not (0 <= int(i) < len(scene.active_mugs)):
        out["failures"] = [str(f) for f in [JudgeFailure.NO_MUG, *failures]]
        return out
    i = int(i)
    scene.p.performCollisionDetection(physicsClientId=scene.client)
    samples = [mug_state(scene, i, table_height, cfg.contact_distance)]
    n_steps = max(1, int(round(cfg.sample_period / scene.config.time_step)))
    n_samples = int(round(cfg.hold_time / (n_steps * scene.config.time_step))) if not failures else 0
    for _ in range(n_samples):
        scene.step(n_steps)
        samples.append(mug_state(scene, i, table_height, cfg.contact_distance))
    heights = [s["height_m"] for s in samples]
    tilts = [s["tilt_deg"] for s in samples]
    contacts = {name: min(s["contacts"][name] for s in samples) for name in FINGER_NAMES}
    if min(heights) < cfg.min_lift:
        failures.append(JudgeFailure.NOT_LIFTED)
    if min(contacts.values()) < 1:
        failures.append(JudgeFailure.NOT_HELD)
    if max(tilts) > cfg.max_tilt_deg:
        failures.append(JudgeFailure.TILTED)
    out.update(
        success=not failures,
        mug=i,
        mug_height_m=heights[0],
        final_height_m=heights[-1],
        min_height_m=min(heights),
        max_tilt_deg=max(tilts),
        contacts=contacts,
        other_links=sorted({name for s in samples for name in s["other_links"]}),
        samples=len(samples),
        hold_s=n_samples * n_steps * scene.config.time_step,
        failures=[str(f) for f in failures],
    )
    return out


def grasp_judge(
    scene, table_height: float, config: JudgeConfig | None = None
) -> Callable[[LoopResult], dict]:
    """The ``judge`` callable of ``LoopRunner`` for ``scene``: ``judge(result) -> judge_grasp(...)``."""
    cfg = config or JudgeConfig()

    def judge(res: LoopResult) -> dict:
        return {**judge_grasp(scene, res, table_height, cfg), "config": asdict(cfg)}

    return judge


__all__ = ["JudgeConfig", "JudgeFailure", "NoMotionConfig", "grasp_judge", "judge_grasp", "judge_no_motion",
           "mug_state"]
