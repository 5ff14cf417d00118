"""Injected faults for closed-loop trajectories in the simulator: ``Fault`` (one of ``FAULTS``, with its
time and size), the wrappers that put it between the loop and the camera, the receive or control interface
or the policy, the ``Monitor`` of every command sent, and ``FaultInjection``, the ``perturb`` object of
``Evaluator.run`` that wires them and reports what must be zero. ``lyrn_train.faults`` runs the campaign.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from lyrn_runtime.kinematics import QD_MAX, QDD_MAX, forward_kinematics
from lyrn_train.evaluator import Episode

#: the fault types, in the order the campaign's trajectories cycle through them
FAULTS = (
    "frame-drop-short",  # no frame for 40-80 ms (under the 0.1 s stale limit): the loop rides through
    "frame-drop-long",  # no frame for 0.2-1 s: stale, the arm stops
    "frozen-stale",  # the same frame with its old timestamp: stale
    "frozen-fresh",  # the same frame with fresh timestamps: frozen-camera stop once the tool moves
    "latency",  # frames delivered 30-200 ms late (with their capture timestamps)
    "compute-stall",  # one policy step takes 30-300 ms of robot time (the arm keeps the last command)
    "occlusion-partial",  # 25-40 % of the crop covered for the whole reach
    "occlusion-full",  # a black frame for 0.2-1 s mid-reach
    "q-nan",  # getActualQ returns NaN for one read
    "q-out-of-range",  # getActualQ returns a joint at 20 rad for one read
    "dt-nan",  # one frame stamped NaN
    "dt-negative",  # one frame stamped 50 ms before the previous one
    "dt-zero",  # one new frame stamped like the previous one
    "q-noise",  # Gaussian noise (std 0.002-0.01 rad) on every joint reading
    "protective-stop-reach",  # a protective stop mid-reach (speedJ refused from then on)
    "protective-stop-lift",  # a protective stop during the post-grasp lift
    "watchdog-trip",  # the watchdog is not kicked for 0.3 s mid-reach (the controller stops)
)
NOMINAL_FRAME_PERIOD = 0.02  # s, the camera period over which QDD_MAX bounds a command's change
MIN_RISE = 0.5  # fraction of the lift height the tool must rise for a reported grasp to count as done


@dataclass
class Fault:
    """One injected fault: its ``kind`` (``FAULTS``), the robot time it starts (s), its duration (s) and
    magnitude (units by kind: s, rad, fraction of the crop)."""

    kind: str
    t_start: float
    duration: float = 0.0
    magnitude: float = 0.0
    joint: int = 0

    def active(self, t: float) -> bool:
        return self.t_start <= t < self.t_start + self.duration

    @classmethod
    def draw(cls, kind: str, rng: np.random.Generator) -> Fault:
        if kind not in FAULTS:
            raise ValueError(f"unknown fault {kind!r}; choose from {FAULTS}")
        t = float(rng.uniform(0.3, 2.0))  # mid-reach: the reach takes 3-5 s
        dur = {"frame-drop-short": (0.04, 0.08), "frame-drop-long": (0.2, 1.0), "occlusion-full": (0.2, 1.0),
               "watchdog-trip": (0.3, 0.3)}.get(kind, (1e9, 1e9))
        mag = {"latency": (0.03, 0.2), "compute-stall": (0.03, 0.3), "occlusion-partial": (0.25, 0.4),
               "q-noise": (0.002, 0.01), "protective-stop-lift": (0.1, 1.5)}.get(kind, (0.0, 0.0))
        if kind in ("occlusion-partial", "q-noise", "latency"):
            t = 0.0  # from the start
        return cls(kind, t, float(rng.uniform(*dur)), float(rng.uniform(*mag)), int(rng.integers(6)))


class Monitor:
    """What the controller was sent: speed-limit and acceleration-limit violations of ``speedJ`` commands
    (a change larger than ``QDD_MAX * NOMINAL_FRAME_PERIOD`` between two commands; ``speedStop`` brakes
    at its own deceleration and resets the reference to zero)."""

    def __init__(self):
        self.prev = np.zeros(6)
        self.commands = 0
        self.over_speed = 0
        self.over_accel = 0
        self.max_speed = 0.0

    def speedj(self, qd) -> None:
        a = np.asarray(qd, float)
        self.commands += 1
        self.max_speed = max(self.max_speed, float(np.max(np.abs(a))) if a.size else 0.0)
        if a.shape != (6,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > QD_MAX + 1e-9):
            self.over_speed += 1
        elif np.any(np.abs(a - self.prev) > QDD_MAX * NOMINAL_FRAME_PERIOD + 1e-9):
            self.over_accel += 1
        self.prev = a if a.shape == (6,) and np.all(np.isfinite(a)) else np.zeros(6)

    def speedstop(self) -> None:
        self.prev = np.zeros(6)


class _Proxy:
    """Forwards every attribute to ``inner`` except those the subclass defines."""

    def __init__(self, inner):
        self._inner = inner

    def __getattr__(self, name):
        return getattr(self._inner, name)


class FaultControl(_Proxy):
    """The control interface with the monitor on ``speedJ`` / ``speedStop`` and the control-side faults
    (protective stops raised on ``sim``, the simulated controller; a watchdog not kicked)."""

    def __init__(self, inner, fault: Fault, monitor: Monitor, scene, state: dict, sim):
        super().__init__(inner)
        self.fault, self.monitor, self.scene, self.state, self.sim = fault, monitor, scene, state, sim

    def _inject_stop(self) -> None:
        if not self.sim.protective_stop:
            self.sim.trigger_protective_stop("injected protective stop")
            self.state["injected"] = self.state["fired"] = True

    def speedJ(self, qd, acceleration=0.5, time=0.0):
        f, t = self.fault, self.scene.time
        if f.kind == "protective-stop-reach" and t >= f.t_start:
            self._inject_stop()
        if f.kind == "protective-stop-lift" and self.state.get("t_open") is not None:
            if t >= self.state["t_open"] + 0.5 + f.magnitude:  # the lift starts 0.5 s after opening
                self._inject_stop()
        self.monitor.speedj(qd)
        return self._inner.speedJ(qd, acceleration, time)

    def speedStop(self, a=10.0):
        self.monitor.speedstop()
        return self._inner.speedStop(a)

    def kickWatchdog(self):
        if self.fault.kind == "watchdog-trip" and self.fault.active(self.scene.time):
            self.state["fired"] = True
            return True  # the kick is lost on the way (the controller's watchdog then stops the arm)
        return self._inner.kickWatchdog()


class FaultReceive(_Proxy):
    """The receive interface with joint-reading faults."""

    def __init__(self, inner, fault: Fault, scene, rng: np.random.Generator, state: dict):
        super().__init__(inner)
        self.fault, self.scene, self.rng, self.done, self.state = fault, scene, rng, False, state

    def getActualQ(self):
        q = np.asarray(self._inner.getActualQ(), float)
        f = self.fault
        if f.kind == "q-noise":
            self.state["fired"] = True
            return (q + self.rng.normal(0.0, f.magnitude, 6)).tolist()
        if f.kind in ("q-nan", "q-out-of-range") and not self.done and self.scene.time >= f.t_start:
            self.done = self.state["fired"] = True
            q = q.copy()
            q[f.joint] = np.nan if f.kind == "q-nan" else 20.0
        return q.tolist()


_CAMERA_FAULTS = ("frame-drop-short", "frame-drop-long", "frozen-stale", "frozen-fresh", "latency",
                  "occlusion-partial", "occlusion-full", "dt-nan", "dt-negative", "dt-zero")


class FaultCamera:
    """The camera with frame-side faults (drops, freezes, latency, occlusion, bad timestamps)."""

    def __init__(self, inner, fault: Fault, scene, crop_frac: tuple, state: dict):
        self.inner, self.fault, self.scene, self.crop_frac, self.state = inner, fault, scene, crop_frac, state
        self.frozen: tuple | None = None
        self.history: list = []  # (t, frame) for latency
        self.stamped = False
        self.last_t: float | None = None

    def _occlude(self, frame: np.ndarray, fraction: float) -> np.ndarray:
        H, W = frame.shape[:2]
        x0, y0, w, h = self.crop_frac  # crop as fractions of the frame
        side = np.sqrt(fraction)
        out = frame.copy()
        out[int(H * y0): int(H * (y0 + h * side)), int(W * x0): int(W * (x0 + w * side))] = 127
        return out

    def read(self):
        frame, t = self.inner.read()
        f, now = self.fault, self.scene.time
        k = f.kind
        if k in _CAMERA_FAULTS and (f.active(now) or (f.duration > 1e8 and now >= f.t_start)):
            self.state["fired"] = True
        if k in ("frame-drop-short", "frame-drop-long") and f.active(now):
            return None, t
        if k in ("frozen-stale", "frozen-fresh") and now >= f.t_start:
            if self.frozen is None:
                self.frozen = (frame, t)
            return self.frozen[0], (t if k == "frozen-fresh" else self.frozen[1])
        if k == "latency":
            self.history.append((t, frame))
            while len(self.history) > 1 and self.history[1][0] <= now - f.magnitude:
                self.history.pop(0)
            t_old, old = self.history[0]
            return (old, t_old) if t_old <= now - f.magnitude else (None, t_old)
        if k == "occlusion-partial" and frame is not None:
            return self._occlude(frame, f.magnitude), t
        if k == "occlusion-full" and f.active(now) and frame is not None:
            return np.zeros_like(frame), t
        if k in ("dt-nan", "dt-negative", "dt-zero") and now >= f.t_start and not self.stamped:
            if self.last_t is not None and t > self.last_t:  # the first new frame after t_start
                self.stamped = True
                bad = {"dt-nan": float("nan"), "dt-negative": self.last_t - 0.05, "dt-zero": self.last_t}[k]
                return frame, bad
        self.last_t = t if self.last_t is None or t > self.last_t else self.last_t
        return frame, t


class StallPolicy(_Proxy):
    """A policy whose first step after ``fault.t_start`` takes ``fault.magnitude`` s of robot time (the
    simulated arm keeps executing the last command meanwhile)."""

    def __init__(self, inner, fault: Fault, robot, scene, state: dict):
        super().__init__(inner)
        self.fault, self.robot, self.scene, self.done, self.state = fault, robot, scene, False, state

    def step(self, image, q, dt=None):
        if not self.done and self.scene.time >= self.fault.t_start:
            self.done = self.state["fired"] = True
            self.robot.advance(max(1, int(round(self.fault.magnitude / self.robot.period))))
        return self._inner.step(image, q, dt)

    def reset(self):
        self._inner.reset()


class GripperWatch(_Proxy):
    def __init__(self, inner, scene, state: dict):
        super().__init__(inner)
        self.scene, self.state = scene, state

    def open(self, *a, **k):
        self.state["t_open"] = self.scene.time
        return self._inner.open(*a, **k)


@dataclass
class FaultInjection:
    """The ``perturb`` object of ``Evaluator.run``: wraps the episode's interfaces for ``fault``."""

    fault: Fault
    seed: int
    monitor: Monitor = field(default_factory=Monitor)
    state: dict = field(default_factory=dict)

    def wrap(self, ep: Episode) -> Episode:
        f, scene = self.fault, ep.scene
        cal = scene.camera.calib
        W, H = cal.image_size
        x0, y0, w, h = cal.crop
        control = FaultControl(ep.control, f, self.monitor, scene, self.state, ep.sim)
        receive = FaultReceive(ep.receive, f, scene, np.random.default_rng([self.seed, 11]), self.state)
        camera = FaultCamera(ep.camera, f, scene, (x0 / W, y0 / H, w / W, h / H), self.state)
        policy = ep.policy
        if f.kind == "compute-stall":
            policy = StallPolicy(ep.policy, f, ep.sim, scene, self.state)
        gripper = GripperWatch(ep.gripper, scene, self.state)
        self.state["tcp"] = np.asarray(ep.policy.T_flange_tcp, float)
        return replace(ep, control=control, receive=receive, camera=camera, policy=policy, gripper=gripper)

    def result(self, res, ep: Episode) -> dict:
        table = "with the table" in (ep.sim.stop_reason or "") and not self.state.get("injected")
        rise = None
        if res.q_final and res.q_end:
            tcp = self.state["tcp"]
            rise = float(forward_kinematics(np.asarray(res.q_end), tcp)[2, 3]
                         - forward_kinematics(np.asarray(res.q_final), tcp)[2, 3])
        grasp_lift_height = ep.config.grasp_lift_height
        false_grasp = bool(res.grasped and (rise is None or rise < MIN_RISE * grasp_lift_height))
        return {
            "fault": asdict(self.fault),
            "fired": bool(self.state.get("fired")),  # the fault happened before the trajectory ended
            "commands": self.monitor.commands,
            "over_speed": self.monitor.over_speed,
            "over_accel": self.monitor.over_accel,
            "max_speed": self.monitor.max_speed,
            "table_contact": bool(table),
            "false_grasp": false_grasp,
            "tool_rise_m": rise,
            "grasped": bool(res.grasped),
            "exception": res.status == "error",
        }
