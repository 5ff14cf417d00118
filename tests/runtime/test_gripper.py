"""The Robotiq 2F-85 driver against a fake URCap server speaking the socket protocol's bytes, and the loop's
grasp with a gripper that fails (a stop with the arm at rest, never an exception)."""

import socket

import numpy as np
import pytest
from _fake_urcap import FakeURCap
from test_loop import FakeCamera, FakeRobot, ScriptPolicy

from lyrn_runtime.gripper import (
    Gripper,
    GripperError,
    ObjectStatus,
    RobotiqConfig,
    RobotiqGripper,
    open_robotiq,
    wait_at_rest,
)
from lyrn_runtime.loop import LoopConfig, LoopRunner


def _gripper(server: FakeURCap, **cfg) -> RobotiqGripper:
    return RobotiqGripper(
        RobotiqConfig("127.0.0.1", server.port, reply_timeout=0.3, poll=0.001, **cfg)
    ).connect()


def test_activation_sequence_from_reset():
    with FakeURCap(activation_reads=3) as srv, _gripper(srv) as g:
        assert isinstance(g, Gripper)
        g.activate()
        assert srv.regs["STA"] == 3 and srv.regs["ACT"] == 1
    assert srv.lines[:5] == ["GET STA", "SET ACT 0", "SET ATR 0", "GET ACT", "GET STA"]
    i = srv.lines.index("SET ACT 1")
    assert srv.lines[i + 1 : i + 3] == ["GET ACT", "GET STA"] and srv.lines.count("GET STA") >= 4


def test_an_active_gripper_is_not_reset():
    with FakeURCap(active=True) as srv, _gripper(srv) as g:
        g.activate()
    assert srv.lines == ["GET STA"]


@pytest.mark.parametrize("newline", [False, True])
def test_close_then_open_without_an_object(newline):
    with (
        FakeURCap(newline=newline) as srv,
        open_robotiq(
            RobotiqConfig("127.0.0.1", srv.port, speed=200, force=30, reply_timeout=0.3, poll=0.001)
        ) as g,
    ):
        assert "SET POS 255 SPE 200 FOR 30 GTO 1" in srv.lines  # closed before the reach
        assert g.position() == 255 and not g.is_moving() and not g.object_detected()
        assert g.open() and g.is_moving()
        wait_at_rest(g, 1.0, 0.001)
        assert g.position() == 0 and g.object_status() is ObjectStatus.AT_POSITION and not g.object_detected()
        assert srv.lines[-1] == "GET OBJ"


def test_opening_inside_a_mug_detects_it():
    with FakeURCap(active=True, object_at=140) as srv, _gripper(srv) as g:
        assert g.open() is True
        wait_at_rest(g, 1.0, 0.001)
        assert g.object_status() is ObjectStatus.STOPPED_OPENING and g.object_detected()
        assert g.position() == 140
    assert "SET POS 0 SPE 128 FOR 100 GTO 1" in srv.lines


def test_replies_split_across_segments():
    with FakeURCap(active=True, split=True, newline=True) as srv, _gripper(srv) as g:
        assert g.get_var("STA") == 3 and g.get_var("POS") == 255
        g.set_vars(SPE=10)


def test_an_inactive_gripper_refuses_motions():
    with FakeURCap() as srv, _gripper(srv) as g:  # reset, never activated
        assert g.open() is False and g.close() is False
    assert not any(line.startswith("SET POS") for line in srv.lines)


def test_a_reply_timeout_drops_the_connection():
    with FakeURCap(active=True, misbehave={"GET OBJ": "silent"}) as srv, _gripper(srv) as g:
        assert g.open()
        with pytest.raises(GripperError, match=r"127\.0\.0\.1:\d+ did not answer 'GET OBJ' within 0\.3 s"):
            g.is_moving()
        with pytest.raises(GripperError, match="is not connected .dropped after: .*did not answer"):
            g.position()  # a late reply cannot be read as the answer to this command


@pytest.mark.parametrize(
    ("reply", "match"),
    [
        ("garbage", r"replied '.*' to 'GET POS' \(expected 'POS <integer>'\)"),
        ("STA 3", r"replied 'STA 3' to 'GET POS'"),
        ("POS x1", r"replied 'POS x1' to 'GET POS'"),
    ],
)
def test_garbage_replies(reply, match):
    with FakeURCap(active=True, misbehave={"GET POS": reply}) as srv, _gripper(srv) as g:
        with pytest.raises(GripperError, match=match):
            g.position()


def test_a_set_not_acknowledged_is_an_error():
    with (
        FakeURCap(active=True, misbehave={"SET POS 0 SPE 128 FOR 100 GTO 1": "?"}) as srv,
        _gripper(srv) as g,
    ):
        with pytest.raises(
            GripperError, match=r"replied '\?' to 'SET POS 0 SPE 128 FOR 100 GTO 1' \(expected 'ack'\)"
        ):
            g.open()


def test_a_closed_connection_and_a_refused_one():
    with FakeURCap(active=True, misbehave={"GET FLT": "close"}) as srv, _gripper(srv) as g:
        with pytest.raises(GripperError, match="closed the connection after 'GET FLT'"):
            g.fault()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, not listening: the connection is refused
        with pytest.raises(
            GripperError, match=rf"cannot connect to the Robotiq gripper at 127\.0\.0\.1:{port}"
        ):
            RobotiqGripper(RobotiqConfig("127.0.0.1", port, connect_timeout=0.5)).connect()


def test_an_activation_that_never_completes_names_the_fault():
    with FakeURCap(stuck_activating=True) as srv, _gripper(srv, activation_timeout=0.2) as g:
        srv.regs["FLT"] = 5
        with pytest.raises(
            GripperError, match=r"did not finish its activation within 0\.2 s \(STA 1, fault FLT 5\)"
        ):
            g.activate()


def test_config_is_validated():
    with pytest.raises(ValueError, match=r"speed must be an integer in \[0, 255\], got 300"):
        RobotiqConfig("h", speed=300)
    with pytest.raises(ValueError, match="open_position .* must be below closed_position"):
        RobotiqConfig("h", open_position=200, closed_position=100)
    with pytest.raises(ValueError, match="port"):
        RobotiqConfig("h", port=0)


# ----------------------------------------------------------------------------- the loop's grasp
def _run(gripper, **cfg):
    r = FakeRobot()
    r.q = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0])
    config = LoopConfig(
        **{"max_time": 1.0, "gripper_settle": 0.01, "hold_time": 0.01, "grasp_lift_height": 0.01, **cfg}
    )
    with LoopRunner(
        r,
        r,
        FakeCamera(r),
        ScriptPolicy(["tracking"] * 3 + ["converged"]),
        gripper=gripper,
        config=config,
        clock=lambda: r.t,
    ) as runner:
        return runner.run(), r


def test_the_loop_grasps_with_the_robotiq_driver():
    with FakeURCap(active=True, object_at=140, motion_reads=5) as srv, _gripper(srv) as g:
        res, r = _run(g)
    assert res.status == "converged" and res.grasped and res.object_detected, res.reason
    assert "SET POS 0 SPE 128 FOR 100 GTO 1" in srv.lines and r.calls[-1] == "speedStop"


def test_a_gripper_that_stops_answering_mid_grasp_is_a_stop():
    with FakeURCap(active=True, misbehave={"GET OBJ": "silent"}) as srv, _gripper(srv) as g:
        res, r = _run(g)
    assert res.status == "stopped" and not res.grasped
    assert res.reason.startswith("gripper: the Robotiq gripper at 127.0.0.1:")
    assert "did not answer 'GET OBJ'" in res.reason and res.reason.endswith("the grasp did not happen")
    assert r.calls[-1] == "speedStop"


def test_a_gripper_replying_garbage_mid_grasp_is_a_stop():
    with FakeURCap(active=True, misbehave={"GET STA": "garbage"}) as srv, _gripper(srv) as g:
        res, r = _run(g)
    assert (
        res.status == "stopped" and "replied" in res.reason and not res.grasped and r.calls[-1] == "speedStop"
    )


def test_fingers_that_never_rest_are_a_stop():
    class Restless:
        def open(self):
            return True

        def is_moving(self):
            return True

        def object_detected(self):
            return False

    res, r = _run(Restless(), gripper_timeout=0.1)
    assert res.status == "stopped" and "still move 0.1 s after the settle" in res.reason
    assert not res.grasped and r.calls[-1] == "speedStop"
    after_reach = r.calls[r.calls.index("speedStop") :]
    assert after_reach.count("kick") >= 0.1 / 0.002  # the watchdog kept being kicked while waiting


def test_without_a_gripper_the_run_ends_at_convergence():
    res, r = _run(None)
    assert res.status == "converged" and not res.grasped and res.object_detected is None
