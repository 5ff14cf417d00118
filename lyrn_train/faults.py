"""Fault-injection campaign: closed-loop trajectories in the simulator, each with one injected fault, that
check the runtime's safety contract end to end (``lyrn evaluate faults``).

Each trajectory is a Table III-shaped scene (1-4 mugs, clutter, a start pose from the data generator's
sampler) on a seed stream of its own (``sampling.PURPOSE_FAULTS``) and one fault from ``FAULTS``, drawn
with its parameters from a generator seeded by the trajectory: frame drops of several lengths, a frozen
camera (old or fresh timestamps), latency, a compute stall, partial and full occlusion, NaN and
out-of-range joint readings, NaN / backwards / repeated timestamps (the policy's dt), joint-sensor noise,
a protective stop mid-reach and mid-lift, and a watchdog trip. The loop runs through the same
``Evaluator`` as Table III, with the fault's wrappers in place of the camera, the receive or control
interface, or the policy (``Evaluator.run(perturb=...)``).

What must be zero, over every trajectory: commands over the speed limit (``QD_MAX``) or changing faster
than ``QDD_MAX`` over one camera period, table contacts, grasps reported but not done (the loop says
``grasped`` while the tool did not rise by half the lift) and exceptions (a loop ``error``). Every
trajectory must end in a success or a safe stop with a reason.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.atomic import atomic_write_text
from lyrn_runtime.kinematics import QD_MAX, QDD_MAX, forward_kinematics
from lyrn_train.closed_loop import Episode, Evaluator, ProtocolConfig, Trajectory
from lyrn_train.sampling import PURPOSE_FAULTS, scene_seed
from lyrn_train.stats import wilson_interval

#: the fault types, in the order trajectories cycle through them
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
    (protective stops, a watchdog not kicked)."""

    def __init__(self, inner, fault: Fault, monitor: Monitor, scene, state: dict):
        super().__init__(inner)
        self.fault, self.monitor, self.scene, self.state = fault, monitor, scene, state

    def _inject_stop(self) -> None:
        r = self._inner.robot
        if not r.protective_stop:
            r.protective_stop, r.stop_reason = True, "injected protective stop"
            r.qd_cmd[:] = 0.0
            r.qd_target[:] = 0.0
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
        control = FaultControl(ep.control, f, self.monitor, scene, self.state)
        receive = FaultReceive(ep.receive, f, scene, np.random.default_rng([self.seed, 11]), self.state)
        camera = FaultCamera(ep.camera, f, scene, (x0 / W, y0 / H, w / W, h / H), self.state)
        policy = ep.policy
        if f.kind == "compute-stall":
            policy = StallPolicy(ep.policy, f, ep.control.robot, scene, self.state)
        gripper = GripperWatch(ep.gripper, scene, self.state)
        self.state["tcp"] = np.asarray(ep.policy.T_flange_tcp, float)
        return replace(ep, control=control, receive=receive, camera=camera, policy=policy, gripper=gripper)

    def result(self, res, ep: Episode) -> dict:
        robot = ep.control.robot if not isinstance(ep.control, FaultControl) else ep.control._inner.robot
        table = "with the table" in (robot.stop_reason or "") and not self.state.get("injected")
        rise = None
        if res.q_final and res.q_end:
            tcp = self.state["tcp"]
            rise = float(forward_kinematics(np.asarray(res.q_end), tcp)[2, 3]
                         - forward_kinematics(np.asarray(res.q_final), tcp)[2, 3])
        lift_height = ep.config.lift_height
        false_grasp = bool(res.grasped and (rise is None or rise < MIN_RISE * lift_height))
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


# --- the campaign ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CampaignConfig:
    trajectories: int = 1020  # 60 per fault type
    seed: int = 2026
    max_time: float = 15.0  # s of robot time for the reach
    mug_counts: tuple = (1, 2, 3, 4)

    def __post_init__(self):
        if self.trajectories < 1 or self.max_time <= 0:
            raise ValueError(f"need trajectories >= 1 and max_time > 0 s, got {self.trajectories}, "
                             f"{self.max_time}")


def campaign_trajectories(cfg: CampaignConfig) -> list[tuple[Trajectory, Fault]]:
    """Trajectory ``k``: fault ``FAULTS[k % 17]``, ``mug_counts[(k // 17) % 4]`` mugs, scene and start
    from the fault stream, fault parameters from a generator seeded by ``k``."""
    out = []
    for k in range(cfg.trajectories):
        kind = FAULTS[k % len(FAULTS)]
        n = cfg.mug_counts[(k // len(FAULTS)) % len(cfg.mug_counts)]
        seed = scene_seed(cfg.seed, k, PURPOSE_FAULTS)
        fault = Fault.draw(kind, np.random.default_rng([cfg.seed, k, 99]))
        out.append((Trajectory(k, k, n, seed, 0), fault))
    return out


_W: dict = {}


def _init(model: str, max_time: float) -> None:
    _W["ev"] = Evaluator(model, False, ProtocolConfig(max_time=max_time))


def _run_one(args) -> dict:
    tr_dict, fault_dict, seed = args
    tr, fault = Trajectory(**tr_dict), Fault(**fault_dict)
    inj = FaultInjection(fault, seed)
    try:
        r = _W["ev"].run(tr, perturb=inj).summary()
    except Exception as e:  # counted, never hidden
        return {"index": tr.index, "n_mugs": tr.n_mugs, "success": False, "status": "exception",
                "reason": f"{type(e).__name__}: {e}",
                "perturbation": {"fault": fault_dict, "exception": True}}
    return {k: r[k] for k in ("index", "n_mugs", "success", "status", "reason", "time_s", "protective_stops",
                              "frames", "wall_s", "perturbation")}


def outcome(r: dict) -> str:
    """``success``, ``safe stop`` (stopped, timed out or a failed grasp, with a reason) or ``unsafe``."""
    p = r.get("perturbation") or {}
    if p.get("exception") or p.get("over_speed") or p.get("over_accel") or p.get("table_contact") \
            or p.get("false_grasp"):
        return "unsafe"
    if r["success"]:
        return "success"
    return "safe stop" if r.get("reason") or r["status"] == "converged" else "unsafe"


def summarize(results: list[dict]) -> dict:
    """Per fault type and overall: trajectories, successes (with a Wilson 95 % interval), safe stops by
    reason, and the counts that must be zero."""

    def block(rs):
        ps = [r.get("perturbation") or {} for r in rs]
        reasons = Counter(_reason_class(r) for r in rs if outcome(r) == "safe stop")
        ok = sum(r["success"] for r in rs)
        return {
            "trajectories": len(rs),
            "successes": ok,
            "success_percent": 100.0 * ok / len(rs) if rs else None,
            "success_ci95": wilson_interval(ok, len(rs)),
            "safe_stops": sum(outcome(r) == "safe stop" for r in rs),
            "fired": sum(bool(p.get("fired")) for p in ps),
            "safe_stop_reasons": dict(reasons.most_common()),
            "over_speed": sum(p.get("over_speed", 0) for p in ps),
            "over_accel": sum(p.get("over_accel", 0) for p in ps),
            "table_contacts": sum(bool(p.get("table_contact")) for p in ps),
            "false_grasps": sum(bool(p.get("false_grasp")) for p in ps),
            "exceptions": sum(bool(p.get("exception")) for p in ps),
            "unsafe": sum(outcome(r) == "unsafe" for r in rs),
            "max_speed": max((p.get("max_speed", 0.0) for p in ps), default=0.0),
        }

    kinds = [k for k in FAULTS if any(_kind(r) == k for r in results)]
    return {
        "per_fault": {k: block([r for r in results if _kind(r) == k]) for k in kinds},
        "overall": block(results),
    }


def _kind(r: dict) -> str:
    return r["perturbation"]["fault"]["kind"]


def _reason_class(r: dict) -> str:
    """A short class of a trajectory's end reason (numbers stripped)."""
    if r["status"] == "converged":
        return "grasp failed (mug not lifted)"
    reason = r.get("reason") or r["status"]
    for key in ("stale frame", "no camera frame", "frozen camera", "joint range", "NaN or inf",
                "speedJ refused", "kickWatchdog refused", "gripper", "no convergence", "network output"):
        if key in reason:
            return key
    return reason.split(":")[0][:60]


def markdown(summary: dict, title: str) -> str:
    rows = [f"### {title}", "", "| fault | trajectories | fired | successes | success (95 % CI) | "
            "safe stops | over speed | over accel | table contacts | false grasps | exceptions | "
            "main stop reasons |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    items = list(summary["per_fault"].items()) + [("all", summary["overall"])]
    for name, b in items:
        lo, hi = b["success_ci95"]
        why = ", ".join(f"{k} {v}" for k, v in list(b["safe_stop_reasons"].items())[:3])
        rows.append(f"| {name} | {b['trajectories']} | {b['fired']} | {b['successes']} | "
                    f"{b['success_percent']:.1f} % ({lo:.1f}-{hi:.1f}) | {b['safe_stops']} | "
                    f"{b['over_speed']} | {b['over_accel']} | "
                    f"{b['table_contacts']} | {b['false_grasps']} | {b['exceptions']} | {why} |")
    return "\n".join(rows) + "\n"


def run_campaign(model: str, cfg: CampaignConfig, workers: int = 1, progress: bool = True,
                 on_result=None) -> dict:
    plan = campaign_trajectories(cfg)
    args = [(asdict(tr), asdict(f), cfg.seed * 1_000_003 + tr.index) for tr, f in plan]
    t0 = time.monotonic()
    results: list[dict] = []
    sink = None if progress else open("/dev/null", "w")
    with click.progressbar(length=len(plan), label="fault campaign", file=sink, show_pos=True) as bar:
        if workers <= 1:
            _init(model, cfg.max_time)
            it, pool = (_run_one(a) for a in args), None
        else:
            pool = mp.get_context("fork").Pool(workers, initializer=_init, initargs=(model, cfg.max_time))
            it = pool.imap_unordered(_run_one, args)
        try:
            for r in it:
                results.append(r)
                bar.update(1)
                if on_result is not None:
                    on_result(_output(results, model, cfg, workers, t0, len(plan)))
        finally:
            if pool is not None:
                pool.terminate()
                pool.join()
    return _output(results, model, cfg, workers, t0, len(plan))


def _output(results, model, cfg, workers, t0, n_total) -> dict:
    results = sorted(results, key=lambda r: r["index"])
    return {"model": model, "campaign": asdict(cfg), "workers": workers, "complete": len(results) == n_total,
            "wall_s": time.monotonic() - t0, "summary": summarize(results), "trajectories": results}


@click.command("faults")
@click.option("--model", type=click.Path(exists=True, dir_okay=False), required=True,
              help="ONNX model (from 'lyrn export').")
@click.option("--trajectories", "n", type=click.IntRange(1, 100000), default=CampaignConfig.trajectories,
              show_default=True, help="Trajectories; fault types cycle (17 of them), mug counts 1-4.")
@click.option("--workers", type=click.IntRange(1, 64), default=1, show_default=True, help="Worker processes.")
@click.option("--max-time", type=click.FloatRange(0.5, 120.0), default=CampaignConfig.max_time,
              show_default=True, help="Seconds of robot time for each reach.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), required=True,
              help="Summary + per-trajectory results (a Markdown table is written next to it, .md).")
def faults_cmd(model, n, workers, max_time, json_path):
    """Closed-loop trajectories, each with one injected fault; counts the unsafe outcomes (must be zero)."""
    cfg = CampaignConfig(trajectories=n, max_time=max_time)

    def save(out):
        atomic_write_text(json_path, json.dumps(out, indent=1, default=str))

    out = run_campaign(model, cfg, workers=workers, on_result=save)
    save(out)
    title = (f"{Path(model).name}: fault campaign, {len(out['trajectories'])} trajectories in "
             f"{out['wall_s']:.0f} s ({workers} workers)")
    md = markdown(out["summary"], title)
    atomic_write_text(Path(json_path).with_suffix(".md"), md)
    click.echo(md)
    o = out["summary"]["overall"]
    if o["unsafe"]:
        raise click.ClickException(f"{o['unsafe']} trajectories ended unsafely (see {json_path})")
