"""The closed-loop runner: camera -> policy -> ``speedJ`` on an ur_rtde-style control/receive pair.

Every control period (``LoopConfig.period``, 2 ms = 500 Hz by default) the runner calls
``rtde_c.initPeriod()``, reads the camera, runs the policy only when a *new* frame has arrived (the
latest one; frames come at ~50 Hz, so the last command is re-sent in between), sends
``rtde_c.speedJ(qd, acceleration, period)``, kicks the watchdog (``setWatchdog`` is called once at the
start) and ends with ``rtde_c.waitPeriod(t_start)`` (never a bare sleep). The real ``ur_rtde``
interfaces or ``lyrn_runtime.sim.rtde``'s can be passed.

The arm is stopped (``speedStop``) on any exception, on a stale or missing frame, on a ``stopped``
policy command, on timeout and on exit (the runner is a context manager). On ``converged`` it stops,
opens the gripper inside the cavity (``gripper.open()``; the paper's inner grasp), holds for
``gripper_settle`` and then while ``gripper.is_moving()`` (at most ``gripper_timeout``), records
``gripper.object_detected()``, then lifts the tcp ``grasp_lift_height`` straight up: Cartesian ``speedJ``
along the tcp's -z axis (the goal z points down into the mug) through the body Jacobian, re-evaluated every
period, so the watchdog keeps being kicked and no IK is needed. The gripper is a
``lyrn_runtime.gripper.Gripper``; a refused ``open()``, a ``GripperError`` or fingers that never come to
rest end the run as ``stopped`` with the arm at rest, and without a gripper the run ends at convergence
(a reach-only run). Success is the caller's to judge (``judge``).

Clocks: wall time is ``time.monotonic()``; robot time is ``rtde_r.getTimestamp()`` (simulated time in
the simulator); frame staleness compares the camera's timestamps with ``clock()`` (``time.monotonic``
for real cameras, the simulator's time for its camera).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from lyrn_runtime.camera import FrozenFrameDetector, StaleFrameDetector
from lyrn_runtime.gripper import GripperError
from lyrn_runtime.kinematics import QD_MAX, QDD_MAX, T_FLANGE_TCP, body_jacobian, forward_kinematics
from lyrn_runtime.policy import Command, Status


@dataclass
class LoopConfig:
    """Loop parameters, validated on construction (bounds and units in the messages)."""

    period: float = 0.002  # s, control period (500 Hz; a CB3 runs 125 Hz = 0.008)
    max_time: float = 20.0  # s of robot time before giving up (timeout); `lyrn run` uses it too
    watchdog_hz: float = 10.0  # Hz, setWatchdog(min_frequency): the robot stops if not kicked this often
    frame_max_age: float = 0.1  # s, a frame older than this (or none) stops the arm
    speedj_acceleration: float = 8.0  # rad/s^2, speedJ's acceleration argument
    stop_deceleration: float = 10.0  # rad/s^2, speedStop's argument
    grasp: bool = True  # on converged: open the gripper inside the cavity and lift
    gripper_settle: float = 0.5  # s of robot time (periods) after gripper.open() before lifting
    gripper_timeout: float = 3.0  # s after the settle for the fingers to come to rest (else a stop)
    gripper_poll: float = 0.02  # s of robot time between gripper.is_moving() reads while waiting
    grasp_lift_height: float = 0.10  # m, along the tcp -z axis (up)
    grasp_lift_speed: float = 0.05  # m/s, Cartesian speed of the post-grasp lift (not the recovery's)
    hold_time: float = 0.5  # s of robot time to hold after the lift before judging
    frozen_frames: int = 10  # identical new frames while the tool moves: the camera is frozen (stop)
    frozen_motion: float = 0.02  # m of tcp motion that must change the image

    def __post_init__(self):
        checks = [
            ("period", self.period, 1e-4, 0.1, "s"),
            ("max_time", self.max_time, 0.01, 3600.0, "s"),
            ("watchdog_hz", self.watchdog_hz, 0.1, 1000.0, "Hz"),
            ("frame_max_age", self.frame_max_age, 1e-3, 10.0, "s"),
            ("speedj_acceleration", self.speedj_acceleration, 0.01, 40.0, "rad/s^2"),
            ("stop_deceleration", self.stop_deceleration, 0.01, 40.0, "rad/s^2"),
            ("gripper_settle", self.gripper_settle, 0.0, 10.0, "s"),
            ("gripper_timeout", self.gripper_timeout, 0.0, 30.0, "s"),
            ("gripper_poll", self.gripper_poll, 1e-3, 1.0, "s"),
            ("grasp_lift_height", self.grasp_lift_height, 0.0, 0.5, "m"),
            ("grasp_lift_speed", self.grasp_lift_speed, 1e-3, 0.5, "m/s"),
            ("hold_time", self.hold_time, 0.0, 10.0, "s"),
        ]
        for name, v, lo, hi, unit in checks:
            if not (lo <= float(v) <= hi):
                raise ValueError(f"LoopConfig.{name} must be in [{lo}, {hi}] {unit}, got {v}")
        FrozenFrameDetector(self.frozen_frames, self.frozen_motion)  # validates both


@dataclass
class LoopResult:
    """What one run did. ``status``: converged | timeout | stopped | error (``reason`` says why).
    ``success`` / ``judge`` are filled by the caller's judge function (None without one)."""

    status: str
    reason: str = ""
    time_s: float = 0.0  # robot time from start to the end of the reach (converged, stop or timeout)
    wall_s: float = 0.0  # wall time of the whole run (reach + grasp + lift)
    final_V: float | None = None  # last predicted cLf value
    frames: int = 0  # policy steps (camera frames processed)
    periods: int = 0  # control periods
    loop_hz: float = 0.0  # control periods per wall second
    policy_hz: float = 0.0  # frames per wall second
    status_counts: dict = field(default_factory=dict)  # Command.status -> frames
    target_switches: int = 0  # times the followed target changed
    grasped: bool = False  # the gripper was opened and the lift done
    object_detected: bool | None = None  # the gripper's report once its fingers rested (None: not opened)
    q_final: list = field(default_factory=list)  # (6,) rad at the end of the reach
    q_end: list = field(default_factory=list)  # (6,) rad after the lift
    trace_t: list = field(default_factory=list)  # robot time of each frame, s
    trace_V: list = field(default_factory=list)  # V of each frame (None without target)
    trace_status: list = field(default_factory=list)
    reach: dict | None = None  # what ``on_reach_end(result)`` returned (ground-truth errors, ...)
    success: bool | None = None
    judge: dict | None = None

    def to_dict(self, traces: bool = False) -> dict:
        d = asdict(self)
        if not traces:
            for k in ("trace_t", "trace_V", "trace_status"):
                d.pop(k)
        return d


class Refused(RuntimeError):
    """The controller or the gripper refused a call (protective stop, watchdog, disconnected)."""


def target_key(cmd: Command) -> tuple | None:
    """Where the followed target is: the chosen cluster's mean cell (row, col) rounded to 2 cells for a
    network policy; the chosen goal index for the oracle (no cells); None without a target."""
    if cmd.chosen is None:
        return None
    if cmd.cells.shape[0] == 0:
        return ("goal", int(cmd.chosen))
    c = cmd.cells[cmd.labels == cmd.chosen].mean(axis=0)
    return ("cell", int(round(c[0] / 2.0)), int(round(c[1] / 2.0)))


def _switched(prev: tuple | None, new: tuple | None) -> bool:
    if prev is None or new is None or prev[0] != new[0]:
        return False
    if prev[0] == "goal":
        return prev != new
    return abs(prev[1] - new[1]) + abs(prev[2] - new[2]) > 1  # moved by more than ~2 cells


class LoopRunner:
    """``with LoopRunner(rtde_c, rtde_r, camera, policy, gripper=...) as r: result = r.run()``.

    ``policy``: anything with ``step(image_bgr, q, dt) -> Command`` and ``reset()`` (``Policy``,
    ``OraclePolicy``). ``gripper``: a ``lyrn_runtime.gripper.Gripper`` (None skips the grasp). ``on_frame``:
    called as ``on_frame(frame_bgr, cmd, q, t_robot)`` after each policy step (video, logging).
    ``on_reach_end``: ``on_reach_end(result) -> dict`` called when the reach ends, before the grasp
    (store ground-truth errors there: the grasp moves the object). ``judge``: ``judge(result) -> dict`` with
    a ``"success"`` bool, called at the very end.
    """

    def __init__(
        self,
        rtde_c,
        rtde_r,
        camera,
        policy,
        gripper=None,
        config: LoopConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_frame: Callable | None = None,
        judge: Callable[[LoopResult], dict] | None = None,
        tcp: np.ndarray | None = None,
        on_reach_end: Callable[[LoopResult], dict] | None = None,
    ):
        self.c, self.r, self.camera, self.policy, self.gripper = rtde_c, rtde_r, camera, policy, gripper
        self.config = config if config is not None else LoopConfig()
        self.clock, self.on_frame, self.judge, self.on_reach_end = clock, on_frame, judge, on_reach_end
        self.tcp = np.asarray(
            tcp if tcp is not None else getattr(policy, "T_flange_tcp", T_FLANGE_TCP), float
        )
        self._stopped = True

    def __enter__(self) -> LoopRunner:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        """``speedStop`` (idempotent within a run; never raises)."""
        if self._stopped:
            return
        self._stopped = True
        try:
            self.c.speedStop(self.config.stop_deceleration)
        except Exception:  # the connection may be gone; nothing else to do
            pass

    # -- the run -------------------------------------------------------------------------------------
    def run(self) -> LoopResult:
        """Reach (and grasp on convergence); returns a ``LoopResult``. Never raises except on
        KeyboardInterrupt (after stopping the arm)."""
        wall0 = time.monotonic()
        res = LoopResult(status="timeout")
        self._stopped = False
        try:
            self._reach(res)
            if self.on_reach_end is not None:
                res.reach = dict(self.on_reach_end(res))
            if res.status == "converged" and self.config.grasp and self.gripper is not None:
                self._grasp_and_lift(res)
        except KeyboardInterrupt:
            self.stop()
            raise
        except Refused as e:
            res.status, res.reason, res.grasped = "stopped", str(e), False
        except GripperError as e:
            res.status, res.reason, res.grasped = "stopped", f"gripper: {e}; the grasp did not happen", False
        except Exception as e:
            res.status, res.reason, res.grasped = "error", f"{type(e).__name__}: {e}", False
        finally:
            self.stop()
        res.wall_s = time.monotonic() - wall0
        try:
            res.q_end = [float(v) for v in self.r.getActualQ()]
        except Exception:
            pass
        if self.judge is not None:
            try:
                res.judge = dict(self.judge(res))
                res.success = bool(res.judge.get("success"))
            except Exception as e:
                res.judge, res.success = {"error": f"{type(e).__name__}: {e}"}, False
        return res

    def _reach(self, res: LoopResult) -> None:
        cfg, c, r = self.config, self.c, self.r
        self.policy.reset()
        if c.setWatchdog(cfg.watchdog_hz) is False:
            raise Refused(f"setWatchdog({cfg.watchdog_hz}) refused by the controller")
        detector = StaleFrameDetector(cfg.frame_max_age)
        frozen = FrozenFrameDetector(cfg.frozen_frames, cfg.frozen_motion)
        detector.start(self.clock())
        counts: Counter = Counter()
        qd = np.zeros(6)
        t_robot0 = float(r.getTimestamp())
        wall0 = time.monotonic()
        last_frame_t: float | None = None
        prev_key = None
        while True:
            t_cycle = c.initPeriod()
            frame, t_frame = self.camera.read()
            if detector.update(frame, t_frame):
                q = np.asarray(r.getActualQ(), float)
                dt = None if last_frame_t is None else float(t_frame) - last_frame_t  # policy checks it
                last_frame_t = float(t_frame)
                if self._frozen(frozen, frame, q):
                    res.status = "stopped"
                    res.reason = (f"frozen camera: {frozen.repeats} identical frames while the tool moved "
                                  f"more than {cfg.frozen_motion} m")
                    break
                cmd = self.policy.step(frame, q, dt)
                t_now = float(r.getTimestamp()) - t_robot0
                counts[cmd.status] += 1
                res.frames += 1
                res.final_V = cmd.clf
                res.trace_t.append(t_now)
                res.trace_V.append(cmd.clf)
                res.trace_status.append(cmd.status)
                key = target_key(cmd)
                res.target_switches += int(_switched(prev_key, key))
                prev_key = key if key is not None else prev_key
                if self.on_frame is not None:
                    self.on_frame(frame, cmd, q, t_now)
                if cmd.status in (Status.STOPPED, Status.CONVERGED):
                    res.status, res.reason = str(cmd.status), cmd.reason
                    break
                qd = np.clip(np.nan_to_num(cmd.qd), -QD_MAX, QD_MAX)
            elif detector.stale(self.clock()):
                res.status = "stopped"
                res.reason = (
                    f"stale frame: none newer than {cfg.frame_max_age} s"
                    if detector.last_t is not None
                    else f"no camera frame within {cfg.frame_max_age} s of the start"
                )
                break
            if c.speedJ(qd.tolist(), cfg.speedj_acceleration, cfg.period) is False:
                res.status = "stopped"
                res.reason = "speedJ refused by the controller (protective stop or watchdog)"
                break
            if c.kickWatchdog() is False:
                res.status, res.reason = "stopped", "kickWatchdog refused by the controller"
                break
            res.periods += 1
            c.waitPeriod(t_cycle)
            if float(r.getTimestamp()) - t_robot0 > cfg.max_time:
                res.status, res.reason = "timeout", f"no convergence within {cfg.max_time} s"
                break
        self.stop()
        self._stopped = False
        res.time_s = float(r.getTimestamp()) - t_robot0
        wall = max(time.monotonic() - wall0, 1e-9)
        res.loop_hz, res.policy_hz = res.periods / wall, res.frames / wall
        res.status_counts = dict(counts)
        res.q_final = [float(v) for v in r.getActualQ()]

    def _frozen(self, detector: FrozenFrameDetector, frame, q: np.ndarray) -> bool:
        """Whether the camera is frozen (``FrozenFrameDetector`` on the tcp position); a q that is not six
        finite numbers is left to the policy, which stops on it."""
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            return False
        if not isinstance(frame, np.ndarray) or frame.ndim < 2:
            return False
        return detector.update(frame, forward_kinematics(q, self.tcp)[:3, 3])

    def _hold(self, seconds: float, qd_fn: Callable[[], np.ndarray] | None = None,
              what: str = "hold") -> None:
        """Run periods for ``seconds`` of robot time sending ``qd_fn()`` (or zero), kicking the watchdog.
        Raises ``Refused`` (naming ``what``) when the controller refuses a call."""
        cfg, c, r = self.config, self.c, self.r
        t_end = float(r.getTimestamp()) + seconds
        while float(r.getTimestamp()) < t_end - 1e-9:
            t_cycle = c.initPeriod()
            qd = np.zeros(6) if qd_fn is None else qd_fn()
            if c.speedJ(np.asarray(qd, float).tolist(), cfg.speedj_acceleration, cfg.period) is False:
                raise Refused(f"speedJ refused by the controller during the {what} (protective stop or "
                              "watchdog); the grasp did not happen")
            if c.kickWatchdog() is False:
                raise Refused(f"kickWatchdog refused by the controller during the {what}")
            c.waitPeriod(t_cycle)

    def _lift_qd(self) -> np.ndarray:
        """Joint velocities moving the tcp along its own -z at ``grasp_lift_speed`` (body twist (omega, v)),
        ramped from the previous lift command at ``QDD_MAX`` per control period."""
        q = np.asarray(self.r.getActualQ(), float)
        J = body_jacobian(q, self.tcp)
        twist = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -self.config.grasp_lift_speed])
        qd = np.linalg.lstsq(J, twist, rcond=None)[0]
        m = float(np.max(np.abs(qd) / QD_MAX))
        qd = qd / m if m > 1.0 else qd
        step = QDD_MAX * self.config.period
        self._lift_prev = self._lift_prev + np.clip(qd - self._lift_prev, -step, step)
        return self._lift_prev

    def _wait_for_fingers(self) -> None:
        """Hold (periods, watchdog kicked) while ``gripper.is_moving()``, reading it every ``gripper_poll``;
        ``Refused`` after ``gripper_timeout`` s."""
        cfg, r = self.config, self.r
        t_end = float(r.getTimestamp()) + cfg.gripper_timeout
        while self.gripper.is_moving():
            if float(r.getTimestamp()) >= t_end - 1e-9:
                raise Refused(f"the gripper's fingers still move {cfg.gripper_timeout} s after the settle; "
                              "the grasp did not happen")
            self._hold(cfg.gripper_poll, what="gripper settle")

    def _grasp_and_lift(self, res: LoopResult) -> None:
        cfg = self.config
        if self.gripper.open() is False:
            raise Refused("gripper.open() refused; the grasp did not happen")
        self._hold(cfg.gripper_settle, what="gripper settle")
        self._wait_for_fingers()
        res.object_detected = bool(self.gripper.object_detected())
        self._lift_prev = np.zeros(6)
        self._hold(cfg.grasp_lift_height / cfg.grasp_lift_speed, self._lift_qd, what="lift")
        self.stop()
        self._stopped = False
        self._hold(cfg.hold_time, what="hold after the lift")
        res.grasped = True
