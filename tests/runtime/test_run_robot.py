"""``lyrn run --robot`` with click's test runner: ur_rtde stand-ins, a fake camera and policy, and the gripper
a fake URCap server (``--gripper robotiq``) or none (reach only). No robot, no network beyond 127.0.0.1."""

from __future__ import annotations

import json
import sys
import time
import types

import numpy as np
import pytest
from _fake_urcap import FakeURCap
from click.testing import CliRunner

from lyrn_runtime import cli
from lyrn_runtime.calibration_file import DEFAULT_PATH
from lyrn_runtime.policy import Command
from lyrn_runtime.robot import RobotConnection, connect


class Arm:
    """One controller behind the RTDE stand-ins: robot time advances one period per ``waitPeriod``."""

    def __init__(self):
        self.t, self.q, self.qd, self.calls = (
            0.0,
            np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0]),
            np.zeros(6),
            [],
        )
        self.period = 0.002
        self.on_control = lambda: None  # called when the control interface is constructed


@pytest.fixture
def arm(monkeypatch):
    """``rtde_control`` / ``rtde_receive`` / ``dashboard_client`` modules driving one ``Arm``."""
    a = Arm()

    class Control:
        def __init__(self, host, frequency):
            a.calls.append(("control", host, frequency))
            a.period = 1.0 / frequency
            a.on_control()

        def setWatchdog(self, hz):
            a.calls.append(("setWatchdog", hz))
            return True

        def kickWatchdog(self):
            return True

        def initPeriod(self):
            return a.t

        def waitPeriod(self, t0):
            a.t += a.period
            a.q = a.q + a.qd * a.period

        def speedJ(self, qd, acc, t):
            a.qd = np.asarray(qd, float)
            return True

        def speedStop(self, acc=10.0):
            a.calls.append("speedStop")
            a.qd = np.zeros(6)

        def stopScript(self):
            a.calls.append("stopScript")

        def disconnect(self):
            a.calls.append("control.disconnect")

    class Receive:
        def __init__(self, host, frequency):
            pass

        def getActualQ(self):
            return a.q.tolist()

        def getTimestamp(self):
            return a.t

        def disconnect(self):
            a.calls.append("receive.disconnect")

    class Dashboard:
        def __init__(self, host, port=29999):
            a.calls.append(("dashboard", host))

        def connect(self, timeout_ms=2000):
            a.calls.append("dashboard.connect")

        def disconnect(self):
            a.calls.append("dashboard.disconnect")

    monkeypatch.setitem(sys.modules, "rtde_control", types.SimpleNamespace(RTDEControlInterface=Control))
    monkeypatch.setitem(sys.modules, "rtde_receive", types.SimpleNamespace(RTDEReceiveInterface=Receive))
    monkeypatch.setitem(sys.modules, "dashboard_client", types.SimpleNamespace(DashboardClient=Dashboard))
    return a


class Camera:
    """A new frame (its pixels counting) on every read, stamped with ``time.monotonic()``."""

    opened: list = []  # (args, kwargs) of every construction

    def __init__(self, *a, **k):
        self.n = 0
        Camera.opened.append((a, k))

    def read(self):
        self.n += 1
        frame = np.zeros((96, 160, 3), np.uint8)
        frame[:2, :2] = self.n % 256
        return frame, time.monotonic()

    def close(self):
        pass


class Policy:
    """Tracks for 5 frames, then converges."""

    T_flange_tcp = np.eye(4)
    meta = None  # check_crop is the rig's no-op

    def __init__(self):
        self.i = 0

    def reset(self):
        self.i = 0

    def step(self, img, q, dt=None):
        self.i += 1
        s = "tracking" if self.i <= 5 else "converged"
        return Command(qd=np.full(6, 0.01) if s == "tracking" else np.zeros(6), clf=1e-4, status=s, reason=s)


@pytest.fixture
def rig(arm, monkeypatch, tmp_path):
    """The arm stand-ins, the fake camera and policy; returns the ``lyrn run --robot`` argument list."""
    monkeypatch.setattr("lyrn_runtime.camera.OpenCVCamera", Camera)
    monkeypatch.setattr("lyrn_runtime.policy.Policy.load", staticmethod(lambda *a, **k: Policy()))
    monkeypatch.setattr("lyrn_runtime.run.check_crop", lambda meta, calib: None)
    model = tmp_path / "m.onnx"
    model.write_bytes(b"stand-in")  # --model must exist; Policy.load is the fake's
    return [
        "run",
        "--robot",
        "ur-rtde://127.0.0.1",
        "--camera",
        "0",
        "--calibration",
        str(DEFAULT_PATH),
        "--model",
        str(model),
        "--max-time",
        "2",
        "--json",
        str(tmp_path / "out.json"),
    ]


def _invoke(args):
    r = CliRunner().invoke(cli.main, [str(a) for a in args])
    assert "Traceback" not in r.output, r.output
    return r


def test_reach_only_without_a_gripper(rig, arm, tmp_path):
    r = _invoke([*rig, "--gripper", "none"])
    assert r.exit_code == 0, (r.output, r.exception)
    assert r.stdout.startswith("REACHED (converged: converged; reach only (--gripper none): no grasp)")
    d = json.loads((tmp_path / "out.json").read_text())
    assert d["gripper"] == "none" and d["status"] == "converged" and d["success"] is None
    assert not d["grasped"] and d["object_detected"] is None
    assert ("setWatchdog", 10.0) in arm.calls and "dashboard.connect" in arm.calls
    assert arm.calls[-4:] == [
        "stopScript",
        "control.disconnect",
        "receive.disconnect",
        "dashboard.disconnect",
    ]


def test_grasp_with_a_robotiq(rig, arm, tmp_path):
    with FakeURCap(object_at=140) as srv:
        at_connect = []
        arm.on_control = lambda: at_connect.extend(srv.lines)
        r = _invoke([*rig, "--gripper-host", "127.0.0.1", "--gripper-port", srv.port])
    assert r.exit_code == 0, (r.output, r.exception)
    assert r.stdout.startswith("SUCCESS (converged"), r.stdout
    d = json.loads((tmp_path / "out.json").read_text())
    assert d["gripper"] == "robotiq" and d["grasped"] and d["object_detected"]
    assert d["judge"] == {"success": True, "object_held": True}
    close, open_ = "SET POS 255 SPE 128 FOR 100 GTO 1", "SET POS 0 SPE 128 FOR 100 GTO 1"
    assert srv.lines.index("SET ACT 1") < srv.lines.index(close) < srv.lines.index(open_)
    # activated and closed, the fingers at rest, before RTDE (and its watchdog) opened; opened after
    assert close in at_connect and at_connect[-1] == "GET OBJ" and open_ not in at_connect


def test_a_gripper_that_does_not_answer_mid_grasp_is_a_safe_stop(rig, arm):
    with FakeURCap(
        misbehave={"GET OBJ": "silent"}, misbehave_after=3
    ) as srv:  # answers the close, not the open
        r = _invoke([*rig, "--gripper-host", "127.0.0.1", "--gripper-port", srv.port])
    assert r.exit_code == 0, (r.output, r.exception)
    assert r.stdout.startswith("FAIL (stopped: gripper: the Robotiq gripper at 127.0.0.1:"), r.stdout
    assert "did not answer 'GET OBJ'" in r.stdout and "speedStop" in arm.calls


def test_no_gripper_server_is_one_line_before_the_arm_connects(rig, arm):
    with FakeURCap() as srv:
        port = srv.port
    r = _invoke([*rig, "--gripper-host", "127.0.0.1", "--gripper-port", port])
    assert r.exit_code == 1 and isinstance(r.exception, SystemExit)
    (line,) = [ln for ln in r.stderr.splitlines() if ln.startswith("Error:")]
    assert line.startswith(f"Error: cannot connect to the Robotiq gripper at 127.0.0.1:{port} (")
    assert line.endswith("(a run without a gripper: --gripper none)")
    assert not any(c[0] == "control" for c in arm.calls if isinstance(c, tuple))  # RTDE never opened


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (
            ["--gripper", "none", "--gripper-port", "5"],
            "--gripper-host and --gripper-port are for --gripper robotiq",
        ),
        (["--gripper", "gecko"], "Invalid value for '--gripper'"),
    ],
)
def test_gripper_option_errors(rig, extra, message):
    r = _invoke([*rig, *extra])
    assert r.exit_code == 2 and message in r.output


def test_gripper_options_are_for_the_real_arm():
    r = _invoke(["run", "--sim", "--oracle", "--gripper", "none"])
    assert r.exit_code == 2 and "--gripper: for --robot (the simulator has its own gripper)" in r.output


def test_connect_returns_the_dashboard_and_closes_all(arm):
    with connect("ur-rtde://10.0.0.9?frequency=125&watchdog=20") as conn:
        assert isinstance(conn, RobotConnection) and conn.dashboard is not None
    assert arm.calls[:3] == [("control", "10.0.0.9", 125.0), ("dashboard", "10.0.0.9"), "dashboard.connect"]
    assert arm.calls[3] == ("setWatchdog", 20.0)  # armed last, after the dashboard answered
    assert arm.calls[-4:] == [
        "stopScript",
        "control.disconnect",
        "receive.disconnect",
        "dashboard.disconnect",
    ]


def test_a_dashboard_that_does_not_answer_closes_rtde(arm, monkeypatch):
    from lyrn_runtime.robot import RobotConnectionError

    class Silent:
        def __init__(self, host, port=29999):
            pass

        def connect(self, timeout_ms=2000):
            raise RuntimeError("Timeout connecting to UR dashboard server.")

    monkeypatch.setitem(sys.modules, "dashboard_client", types.SimpleNamespace(DashboardClient=Silent))
    with pytest.raises(
        RobotConnectionError, match=r"dashboard server \(port 29999\) of the UR5 at 10\.0\.0\.9"
    ):
        connect("ur-rtde://10.0.0.9")
    assert arm.calls[-3:] == ["stopScript", "control.disconnect", "receive.disconnect"]
    assert not any(isinstance(c, tuple) and c[0] == "setWatchdog" for c in arm.calls)


def test_real_frames_are_opened_at_the_calibrated_size_and_undistorted(rig, arm):
    from lyrn_runtime.calibration_file import load
    from lyrn_runtime.undistort import Undistorter

    Camera.opened.clear()
    r = _invoke([*rig, "--gripper", "none"])
    assert r.exit_code == 0, r.output
    (_, kw), = Camera.opened
    calib = load(DEFAULT_PATH)
    assert (kw["width"], kw["height"]) == tuple(calib.image_size)
    assert isinstance(kw["undistort"], Undistorter)


def test_control_overrides_reach_the_policy(rig, monkeypatch):
    """``lyrn run --control FIELD=VALUE`` builds the policy with those ControlConfig fields; a bad field or
    value is a usage error before anything connects, and the oracle takes none."""
    seen = []

    def load(*a, **k):
        seen.append(k.get("control"))
        return Policy()

    monkeypatch.setattr("lyrn_runtime.policy.Policy.load", staticmethod(load))
    r = _invoke([*rig, "--gripper", "none", "--control", "q_weight=0.1", "--control", "blank_std=0"])
    assert r.exit_code == 0, r.output
    assert seen[-1].q_weight == 0.1 and seen[-1].blank_std == 0.0 and seen[-1].k_settle == 25
    r = _invoke([*rig, "--gripper", "none"])
    assert r.exit_code == 0 and seen[-1] is None  # no override: the model's defaults
    for bad, message in (("q_weight=2", "q_weight must be in (0, 1]"), ("nofield=1", "nofield"),
                         ("q_weight", "FIELD=VALUE")):
        n = len(seen)
        r = _invoke([*rig, "--gripper", "none", "--control", bad])
        assert r.exit_code == 2 and "--control" in r.output and message in r.output, r.output
        assert len(seen) == n  # refused before the policy is built
    r = _invoke(["run", "--sim", "--oracle", "--control", "q_weight=0.1"])
    assert r.exit_code == 2 and "--control is for the network policy" in r.output
