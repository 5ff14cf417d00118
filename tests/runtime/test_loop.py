"""LoopRunner against a fake ur_rtde pair (no simulator): periods, watchdog, stops, statuses."""

import numpy as np

from lyrn_runtime.camera import FrozenFrameDetector, StaleFrameDetector, is_stale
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
    """Frames at ``fps`` whose pixels change with the frame index (as a moving arm's would)."""

    def __init__(self, robot, fps=50.0, stop_after=None):
        self.robot, self.fps, self.stop_after = robot, fps, stop_after

    def read(self):
        tick = np.floor(self.robot.t * self.fps + 1e-9) / self.fps
        if self.stop_after is not None and tick > self.stop_after:
            tick = self.stop_after
        frame = np.zeros((192, 320, 3), np.uint8)
        frame[:4, :4] = int(round(tick * self.fps)) % 256
        return frame, tick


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
    """A ``lyrn_runtime.gripper.Gripper`` whose fingers rest at once and hold an object once opened."""

    opened = False

    def activate(self):
        pass

    def open(self):
        self.opened = True
        return True

    def close(self):
        return True

    def is_moving(self):
        return False

    def object_detected(self):
        return self.opened

    def disconnect(self):
        pass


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


class RefusingRobot(FakeRobot):
    """``speedJ`` returns False (a protective stop) once ``refuse_after`` s of robot time have passed."""

    def __init__(self, refuse_after):
        super().__init__()
        self.refuse_after = refuse_after

    def speedJ(self, qd, a, t):
        if self.t >= self.refuse_after:
            self.calls.append("refused")
            return False
        return super().speedJ(qd, a, t)


def _run_with(robot, statuses, camera=None, gripper=None, **cfg):
    g = gripper or FakeGripper()
    config = LoopConfig(**{"max_time": 1.0, "gripper_settle": 0.01, "hold_time": 0.01, **cfg})
    with LoopRunner(robot, robot, camera or FakeCamera(robot), ScriptPolicy(statuses), gripper=g,
                    config=config, clock=lambda: robot.t,
                    judge=lambda res: {"success": res.grasped}) as runner:
        return runner.run(), g


def test_a_refused_speedj_during_the_lift_is_a_stop_not_a_grasp():
    r = RefusingRobot(refuse_after=0.2)  # converged at ~0.1 s; refused inside the 2 s lift
    res, g = _run_with(r, ["tracking"] * 5 + ["converged"])
    assert g.opened and res.status == "stopped" and not res.grasped and not res.success
    assert "during the lift" in res.reason and r.calls.count("refused") == 1 and r.calls[-1] == "speedStop"


def test_a_refused_gripper_is_a_stop():
    class NoGripper(FakeGripper):
        def open(self):
            return False

    res, _ = _run_with(FakeRobot(), ["tracking", "converged"], gripper=NoGripper())
    assert res.status == "stopped" and "gripper" in res.reason and not res.grasped


def test_a_refused_kick_is_a_stop():
    class NoKick(FakeRobot):
        def kickWatchdog(self):
            return False

    res, _ = _run_with(NoKick(), ["tracking"] * 10)
    assert res.status == "stopped" and "kickWatchdog" in res.reason


def test_the_lift_ramps_within_the_acceleration_limit():
    from lyrn_runtime.kinematics import QDD_MAX

    class Recording(FakeRobot):
        sent = []

        def speedJ(self, qd, a, t):
            self.sent.append(np.asarray(qd, float))
            return super().speedJ(qd, a, t)

    r = Recording()
    r.q = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0])
    res, _ = _run_with(r, ["converged"], grasp_lift_height=0.02)
    assert res.grasped
    sent = np.array(r.sent)
    steps = np.abs(np.diff(sent, axis=0))
    big = np.any(steps > QDD_MAX * 0.002 + 1e-9, axis=1)
    assert np.max(np.abs(sent)) > 0.05  # the lift moved
    assert np.all(sent[1:][big] == 0.0)  # only the stop after the lift (speedStop brakes it) jumps


class FrozenCamera(FakeCamera):
    """The same pixels from ``after`` s on; timestamps fresh (``fresh``) or repeated."""

    def __init__(self, robot, after, fresh=True):
        super().__init__(robot)
        self.after, self.fresh, self.last = after, fresh, None

    def read(self):
        frame, t = super().read()
        if t >= self.after:
            self.last = frame if self.last is None else self.last
            return self.last, (t if self.fresh else self.after)
        return frame, t


def test_a_frozen_camera_with_fresh_timestamps_stops_a_moving_arm():
    r = FakeRobot()
    r.q = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0])
    res, _ = _run_with(r, ["tracking"] * 200, camera=FrozenCamera(r, after=0.1), max_time=3.0)
    assert res.status == "stopped" and "frozen camera" in res.reason


def test_a_frozen_camera_with_old_timestamps_goes_stale():
    r = FakeRobot()
    res, _ = _run_with(r, ["tracking"] * 200, camera=FrozenCamera(r, after=0.1, fresh=False), max_time=3.0)
    assert res.status == "stopped" and "stale frame" in res.reason


def test_nan_and_backwards_timestamps_are_not_new_frames():
    class BadClock(FakeCamera):
        def read(self):
            frame, t = super().read()
            return frame, (float("nan") if t >= 0.1 else t)

    r = FakeRobot()
    res, _ = _run_with(r, ["tracking"] * 200, camera=BadClock(r), max_time=3.0)
    assert res.status == "stopped" and "stale frame" in res.reason and res.time_s < 0.3
    d = StaleFrameDetector(0.1)
    assert d.update(np.zeros(1), 1.0) and not d.update(np.zeros(1), 0.5) and not d.update(np.zeros(1), "x")


def test_frozen_detector_needs_motion_and_repeats():
    f = FrozenFrameDetector(frames=3, motion=0.01)
    img = np.zeros((8, 8, 3), np.uint8)
    assert not any(f.update(img, np.zeros(3)) for _ in range(10))  # still arm, same image: fine
    f.reset()
    assert [f.update(img, np.array([0.005 * k, 0, 0])) for k in range(6)] == [False] * 3 + [True] * 3
    img2 = img.copy()
    img2[0, 0] = 1
    assert not f.update(img2, np.array([1.0, 0, 0])) and f.repeats == 0


def test_the_first_frame_may_arrive_within_frame_max_age():
    class Late(FakeCamera):
        """Frames delivered ``lag`` s after capture (a camera with latency)."""

        def __init__(self, robot, lag):
            super().__init__(robot)
            self.lag = lag

        def read(self):
            if self.robot.t < self.lag:
                return None, 0.0
            frame, t = super().read()
            return frame, t - self.lag

    r = FakeRobot()
    res, _ = _run_with(r, ["tracking"] * 5 + ["converged"], camera=Late(r, 0.06))
    assert res.status == "converged"
    r = FakeRobot()
    res, _ = _run_with(r, ["tracking"] * 5 + ["converged"], camera=Late(r, 0.3))
    assert res.status == "stopped" and "no camera frame within" in res.reason
    d = StaleFrameDetector(0.1)
    d.start(1.0)
    assert not d.stale(1.05) and d.stale(1.2)
