"""LoopRunner against a fake ur_rtde pair (no simulator): periods, watchdog, stops, statuses."""

import numpy as np

from lyrn_runtime.camera import StaleFrameDetector, is_stale
from lyrn_runtime.loop import LoopConfig, LoopRunner
from lyrn_runtime.policy import Command


class FakeRobot:
    def __init__(self, period=0.002):
        self.t, self.period, self.q = 0.0, period, np.zeros(6)
        self.calls, self.qd = [], np.zeros(6)

    # control
    def initPeriod(self):
        return self.t

    def waitPeriod(self, t0):
        self.t += self.period
        self.q = self.q + self.qd * self.period

    def speedJ(self, qd, a, t):
        self.calls.append("speedJ")
        self.qd = np.asarray(qd)
        return True

    def speedStop(self, a=10.0):
        self.calls.append("speedStop")
        self.qd = np.zeros(6)

    def setWatchdog(self, f):
        self.calls.append("setWatchdog")

    def kickWatchdog(self):
        self.calls.append("kick")

    # receive
    def getActualQ(self):
        return self.q.tolist()

    def getTimestamp(self):
        return self.t


class FakeCamera:
    def __init__(self, robot, fps=50.0, stop_after=None):
        self.robot, self.fps, self.stop_after = robot, fps, stop_after

    def read(self):
        tick = np.floor(self.robot.t * self.fps + 1e-9) / self.fps
        if self.stop_after is not None and tick > self.stop_after:
            tick = self.stop_after
        return np.zeros((192, 320, 3), np.uint8), tick


class ScriptPolicy:
    def __init__(self, statuses):
        self.statuses, self.i, self.T_flange_tcp = statuses, 0, np.eye(4)

    def reset(self):
        self.i = 0

    def step(self, img, q, dt=None):
        s = self.statuses[min(self.i, len(self.statuses) - 1)]
        self.i += 1
        qd = np.full(6, 0.1) if s == "tracking" else np.zeros(6)
        return Command(qd=qd, clf=1.0 if s != "converged" else 0.0, status=s, reason=s)


class FakeGripper:
    opened = False

    def open(self):
        self.opened = True


def _run(statuses, **kw):
    r = FakeRobot()
    cam = kw.pop("camera", None) or FakeCamera(r)
    g = FakeGripper()
    cfg = LoopConfig(max_time=kw.pop("max_time", 1.0), gripper_settle=0.01, hold_time=0.01)
    with LoopRunner(
        r,
        r,
        cam,
        ScriptPolicy(statuses),
        gripper=g,
        config=cfg,
        clock=lambda: r.t,
        judge=lambda res: {"success": res.grasped},
    ) as runner:
        res = runner.run()
    return res, r, g


def test_converged_grasps_and_lifts():
    res, r, g = _run(["tracking"] * 5 + ["converged"])
    assert res.status == "converged" and res.grasped and g.opened and res.success
    assert res.frames == 6 and res.periods >= 50  # 10 periods per frame at 500 Hz / 50 Hz
    assert r.calls[0] == "setWatchdog" and "kick" in r.calls and r.calls[-1] != "speedJ"
    assert "speedStop" in r.calls
    assert res.status_counts == {"tracking": 5, "converged": 1}


def test_stopped_and_timeout_and_stale():
    res, r, _ = _run(["tracking", "stopped"])
    assert res.status == "stopped" and not res.grasped and "speedStop" in r.calls
    res, r, _ = _run(["tracking"], max_time=0.2)
    assert res.status == "timeout" and r.calls[-1] == "speedStop"
    r2 = FakeRobot()
    res, r, _ = _run(["tracking"], camera=FakeCamera(r2, stop_after=0.0))
    assert res.status in ("stopped", "timeout")


def test_exception_stops_arm():
    class Boom(ScriptPolicy):
        def step(self, *a, **k):
            raise RuntimeError("boom")

    r = FakeRobot()
    with LoopRunner(
        r, r, FakeCamera(r), Boom([]), config=LoopConfig(max_time=0.5), clock=lambda: r.t
    ) as runner:
        res = runner.run()
    assert res.status == "error" and "boom" in res.reason and r.calls[-1] == "speedStop"


def test_stale_helpers():
    assert is_stale(None, 1.0, 0.1) and is_stale(0.0, 1.0, 0.1) and not is_stale(0.95, 1.0, 0.1)
    d = StaleFrameDetector(0.1)
    assert d.stale(0.0)
    assert (
        d.update(np.zeros(1), 0.0) and not d.update(np.zeros(1), 0.0) and not d.stale(0.05) and d.stale(0.2)
    )
