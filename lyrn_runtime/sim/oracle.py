"""Ground-truth grasp trials: the cLf controller on the true mug pose, through the ur_rtde-style interface.

One trial (``grasp_trial``): reset a random scene, start from a random collision-free configuration
near ``Q_HOME``, pick the mug whose goal is nearest to the tcp, drive ``speedJ(gain * clf_control(q,
goal))`` at the control frequency (first to a point ``approach`` m above the goal on its axis, then to
the goal), open the gripper in the cavity, lift 10 cm (the cLf again, on the goal raised by
``lift``) and hold for ``hold`` s. Success: the mug's bottom stays at least ``min_height`` above the
table during the whole hold.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from lyrn_runtime.kinematics import Q_HOME, T_FLANGE_TCP, forward_kinematics
from lyrn_runtime.lyapunov import clf_control
from lyrn_runtime.sim.gripper import SimGripper
from lyrn_runtime.sim.rtde import SimRTDEControl, SimRTDEReceive, connect_sim
from lyrn_runtime.sim.scene import SimScene


@dataclass(frozen=True)
class GraspConfig:
    gain: float = 2.0  # speedJ = gain * u (u of clf_control, rad/s)
    acceleration: float = 4.0  # rad/s^2 for speedJ
    approach: float = 0.0  # m, optional pre-grasp point above the goal (0 = reach the goal directly: the
    # approach-shaped cLf enters the cavity from above by itself)
    pos_tol: float = 0.002  # m, converged when the tcp is this close to the (symmetric) goal ...
    rot_tol: float = 0.02  # rad, ... and its approach axis this close to the goal's
    reach_timeout: float = 8.0  # s of simulated time per reaching stage
    lift: float = 0.10  # m
    hold: float = 1.0  # s
    min_height: float = 0.05  # m, mug bottom above the table during the hold
    start_noise: float = 0.35  # rad, uniform perturbation of Q_HOME for the start
    frequency: float = 500.0  # Hz

    def __post_init__(self):
        if not (0.0 < self.gain <= 10.0):
            raise ValueError(f"gain must be in (0, 10], got {self.gain}")
        if not (0.0 <= self.approach <= 0.3):
            raise ValueError(f"approach must be in [0, 0.3] m, got {self.approach}")
        if not (0.0 < self.lift <= 0.3 and 0.0 < self.min_height <= self.lift):
            raise ValueError(f"need 0 < min_height <= lift <= 0.3 m, got {self.min_height}, {self.lift}")
        if self.frequency not in (125.0, 500.0):
            raise ValueError(f"frequency must be 125 or 500 Hz, got {self.frequency}")


@dataclass
class GraspResult:
    seed: int
    success: bool
    reached: bool
    time_to_converge: float  # s of simulated time from start to the goal (nan if not reached)
    protective_stops: int
    stop_reason: str
    min_mug_height: float  # m, lowest mug bottom above the table during the hold
    final_pos_error: float  # m at the goal

    def to_dict(self) -> dict:
        return {
            k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in asdict(self).items()
        }


def random_start(scene: SimScene, rng: np.random.Generator, noise: float) -> np.ndarray:
    """A collision-free configuration near ``Q_HOME`` with the tcp at least 15 cm above the table."""
    for _ in range(200):
        q = Q_HOME + rng.uniform(-noise, noise, 6)
        scene.set_q(q)
        if (
            forward_kinematics(q, T_FLANGE_TCP)[2, 3] > scene.calib.table_height + 0.15
            and not scene.in_collision()
        ):
            return q
    scene.set_q(Q_HOME)
    return Q_HOME.copy()


def _errors(q: np.ndarray, T_goal: np.ndarray) -> tuple[float, float]:
    T = forward_kinematics(q, T_FLANGE_TCP)
    pos = float(np.linalg.norm(T[:3, 3] - T_goal[:3, 3]))
    ang = float(np.arccos(np.clip(T[:3, 2] @ T_goal[:3, 2], -1.0, 1.0)))
    return pos, ang


def reach(ctrl: SimRTDEControl, recv: SimRTDEReceive, goal_fn, cfg: GraspConfig, timeout: float) -> bool:
    """Closed loop ``speedJ(gain * u)`` until converged on ``goal_fn()`` (4,4), stopped or timed out."""
    t_end = recv.getTimestamp() + timeout
    while recv.getTimestamp() < t_end:
        t0 = ctrl.initPeriod()
        q = np.array(recv.getActualQ())
        T_goal = goal_fn()
        pos, ang = _errors(q, T_goal)
        if pos < cfg.pos_tol and ang < cfg.rot_tol:
            ctrl.speedStop(cfg.acceleration * 2)
            return True
        _, u = clf_control(q, T_goal)
        ctrl.kickWatchdog()
        if not ctrl.speedJ(cfg.gain * u, cfg.acceleration, 1.0 / cfg.frequency):
            return False
        ctrl.waitPeriod(t0)
    ctrl.speedStop(cfg.acceleration * 2)
    return False


def grasp_trial(scene: SimScene, seed: int, cfg: GraspConfig | None = None) -> GraspResult:
    cfg = cfg or GraspConfig()
    rng = np.random.default_rng([seed, 7])
    scene.reset(seed)
    random_start(scene, rng, cfg.start_noise)
    conn = connect_sim(scene, cfg.frequency)
    ctrl, recv, grip = conn.control, conn.receive, conn.gripper
    ctrl.setWatchdog(10.0)
    tcp0 = forward_kinematics(scene.get_q(), T_FLANGE_TCP)[:3, 3]
    goals = scene.mug_goals()
    i = int(np.argmin([np.linalg.norm(G[:3, 3] - tcp0) for G in goals]))

    def goal(offset_z_goal: float = 0.0, lift: float = 0.0):
        def fn():
            G = scene.mug_goals()[i]
            G[:3, 3] += -offset_z_goal * G[:3, 2] + [0.0, 0.0, lift]
            return G

        return fn

    t_start = recv.getTimestamp()
    ok = cfg.approach <= 0 or reach(ctrl, recv, goal(cfg.approach), cfg, cfg.reach_timeout)
    ok = ok and reach(ctrl, recv, goal(), cfg, cfg.reach_timeout)
    t_conv = recv.getTimestamp() - t_start if ok else float("nan")
    pos_err = _errors(np.array(recv.getActualQ()), scene.mug_goals()[i])[0]
    min_h = float("nan")
    success = False
    if ok:
        _settle(ctrl, cfg.frequency, 0.05)
        grip.open()
        T_lift = scene.mug_goals()[i]
        T_lift[2, 3] += cfg.lift
        reach(ctrl, recv, lambda: T_lift, cfg, 3.0)
        heights = []
        for _ in range(int(round(cfg.hold * cfg.frequency))):
            t0 = ctrl.initPeriod()
            ctrl.kickWatchdog()
            ctrl.speedJ(np.zeros(6), cfg.acceleration, 1.0 / cfg.frequency)
            ctrl.waitPeriod(t0)
            heights.append(scene.mug_poses()[i][2, 3] - scene.calib.table_height)
        min_h = float(min(heights))
        success = min_h >= cfg.min_height and not recv.isProtectiveStopped()
    return GraspResult(
        seed,
        bool(success),
        bool(ok),
        float(t_conv),
        conn.sim.n_protective_stops,
        conn.sim.stop_reason,
        min_h,
        pos_err,
    )


def _settle(ctrl: SimRTDEControl, frequency: float, duration: float) -> None:
    ctrl.speedStop(20.0)
    for _ in range(int(round(duration * frequency))):
        t0 = ctrl.initPeriod()
        ctrl.kickWatchdog()
        ctrl.waitPeriod(t0)


__all__ = ["GraspConfig", "GraspResult", "grasp_trial", "random_start", "reach", "SimGripper"]
