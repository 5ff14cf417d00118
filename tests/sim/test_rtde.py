import numpy as np
import pytest

pytest.importorskip("pybullet")

from lyrn_runtime.kinematics import Q_HOME, T_FLANGE_TCP, forward_kinematics  # noqa: E402
from lyrn_runtime.se3 import pose_to_rtde  # noqa: E402
from lyrn_runtime.sim.rtde import connect_sim  # noqa: E402


def _fresh(scene, q=Q_HOME):
    scene.reset(2, n_mugs=1, n_clutter=0)
    scene.set_q(q)
    conn = connect_sim(scene)
    return conn.control, conn.receive, conn


def test_speedj_clamps_and_moves(scene):
    ctrl, recv, _ = _fresh(scene)
    q0 = np.array(recv.getActualQ())
    for _ in range(250):  # 0.5 s
        t0 = ctrl.initPeriod()
        assert ctrl.speedJ([0, 0, 0, 0, 0, 10.0], 15.0, 0.002)
        ctrl.waitPeriod(t0)
    qd = np.array(recv.getActualQd())
    assert abs(qd[5]) <= 3.15 + 1e-3 and qd[5] > 3.0
    assert np.isclose(recv.getTimestamp(), 0.5)
    assert np.array(recv.getActualQ())[5] > q0[5] + 1.0
    np.testing.assert_allclose(
        recv.getActualTCPPose(), pose_to_rtde(forward_kinematics(np.array(recv.getActualQ()), T_FLANGE_TCP))
    )


def test_watchdog_stops_the_arm(scene):
    ctrl, recv, _ = _fresh(scene)
    ctrl.setWatchdog(10.0)
    for _ in range(100):
        t0 = ctrl.initPeriod()
        ctrl.kickWatchdog()
        assert ctrl.speedJ([0.5, 0, 0, 0, 0, 0], 10.0)
        ctrl.waitPeriod(t0)
    assert recv.getActualQd()[0] > 0.4
    for _ in range(150):  # 0.3 s without a kick (> 0.1 s)
        t0 = ctrl.initPeriod()
        ctrl.waitPeriod(t0)
    assert abs(recv.getActualQd()[0]) < 1e-2
    assert not ctrl.speedJ([0.5, 0, 0, 0, 0, 0], 10.0)
    assert ctrl.reuploadScript() and ctrl.speedJ([0.5, 0, 0, 0, 0, 0], 10.0)


def test_protective_stop_on_table_contact(scene):
    ctrl, recv, conn = _fresh(scene)
    stopped = False
    for _ in range(1500):  # shoulder lift down until the arm hits the table
        t0 = ctrl.initPeriod()
        if not ctrl.speedJ([0, 1.0, 0, 0, 0, 0], 5.0):
            stopped = True
            break
        ctrl.waitPeriod(t0)
    assert stopped and recv.isProtectiveStopped() and not ctrl.isProgramRunning()
    assert recv.getSafetyMode() == 3 and conn.dashboard.safetymode() == "Safetymode: PROTECTIVE_STOP"
    for _ in range(25):
        ctrl.waitPeriod(ctrl.initPeriod())
    assert np.abs(recv.getActualQd()).max() < 0.05
    assert not ctrl.speedJ([0, -0.5, 0, 0, 0, 0], 5.0)
    with pytest.raises(RuntimeError, match="Cannot unlock protective stop until 5s after occurrence"):
        conn.dashboard.unlockProtectiveStop()
    conn.sim.t_protective_stop -= conn.sim.cfg.unlock_delay  # as if 5 s had passed
    conn.dashboard.unlockProtectiveStop()
    assert not recv.isProtectiveStopped() and recv.getSafetyMode() == 1
    assert not ctrl.speedJ([0, -0.5, 0, 0, 0, 0], 5.0)  # the control script ended with the stop
    assert ctrl.reuploadScript() and ctrl.isProgramRunning()
    assert ctrl.speedJ([0, -0.5, 0, 0, 0, 0], 5.0)


def test_the_twins_have_only_ur_rtde_methods(scene):
    """Each public method of a twin is one its ur_rtde class has (names from ur_rtde's Python bindings), so
    code run on the simulator does not call what the real arm lacks; simulator-only calls are on ``sim``."""
    control = {"speedJ", "speedStop", "moveJ", "initPeriod", "waitPeriod", "setWatchdog", "kickWatchdog",
               "reuploadScript", "isProgramRunning", "isConnected", "stopScript", "disconnect"}
    receive = {"getActualQ", "getActualQd", "getActualTCPPose", "getTimestamp", "isProtectiveStopped",
               "isEmergencyStopped", "getRobotMode", "getSafetyMode", "isConnected", "disconnect"}
    dashboard = {"connect", "isConnected", "disconnect", "unlockProtectiveStop", "closeSafetyPopup",
                 "closePopup", "powerOn", "brakeRelease", "robotmode", "safetymode", "safetystatus"}
    _, _, conn = _fresh(scene)

    def methods(obj):
        return {n for n in dir(obj) if not n.startswith("_") and callable(getattr(obj, n))}

    assert methods(conn.control) <= control
    assert methods(conn.receive) <= receive
    assert methods(conn.dashboard) <= dashboard
    assert hasattr(conn.sim, "reset") and not hasattr(conn.control, "reset")
    assert not hasattr(conn.control, "unlockProtectiveStop")
    assert not hasattr(conn.control, "isProtectiveStopped")


def test_dashboard_needs_connect_and_reset_clears_stops(scene):
    _, recv, conn = _fresh(scene)
    conn.dashboard.disconnect()
    with pytest.raises(RuntimeError, match="not connected"):
        conn.dashboard.unlockProtectiveStop()
    conn.dashboard.connect()
    conn.sim.trigger_protective_stop("test")
    assert recv.isProtectiveStopped() and not conn.control.speedJ([0.1] * 6, 1.0)
    assert conn.sim.n_protective_stops == 0 and conn.sim.stop_reason == "test"
    conn.sim.reset()
    assert not recv.isProtectiveStopped() and conn.control.speedJ([0.1] * 6, 1.0)


def test_protective_stop_on_self_contact(scene):
    ctrl, recv, conn = _fresh(scene)
    stopped = False
    for _ in range(1500):  # fold the forearm back over the shoulder until the wrist hits it
        t0 = ctrl.initPeriod()
        if not ctrl.speedJ([0, 0, -3.0, 0, 0, 0], 10.0):
            stopped = True
            break
        ctrl.waitPeriod(t0)
    assert stopped and "self" in conn.sim.stop_reason


def test_movej_reaches_target(scene):
    ctrl, recv, _ = _fresh(scene)
    target = Q_HOME + np.array([0.2, -0.1, 0.1, 0.1, -0.2, 0.3])
    assert ctrl.moveJ(target, 1.0, 2.0)
    np.testing.assert_allclose(recv.getActualQ(), target, atol=2e-3)


def test_movej_follows_the_joint_line_and_arrives_at_rest(scene):
    """As the UR's moveJ: all joints arrive together (the path is the joint-space line, which a planner
    checks), and a target the motors settle ~1e-4 rad short of still counts as reached."""
    ctrl, recv, conn = _fresh(scene)
    q0 = np.asarray(recv.getActualQ(), float)
    target = q0 + np.array([0.6, -0.2, 0.3, 0.0, -0.5, 0.1])
    path = []
    advance = conn.sim.advance

    def recording(n=1):
        advance(n)
        path.append(np.asarray(scene.get_q(), float))

    conn.sim.advance = recording
    assert ctrl.moveJ(target, 1.0, 2.0)
    d = target - q0
    for q in path:
        s = float(np.dot(q - q0, d) / np.dot(d, d))
        assert np.abs(q - (q0 + s * d)).max() < 0.03  # rad off the line
    assert np.abs(np.asarray(recv.getActualQ()) - target).max() < 5e-4


def test_sim_gripper_is_a_gripper(scene):
    from lyrn_runtime.gripper import Gripper
    from lyrn_runtime.sim.gripper import STROKE

    _, _, conn = _fresh(scene)
    g = conn.gripper
    assert isinstance(g, Gripper)
    g.activate()
    assert not g.object_detected()  # no command yet
    assert g.open() is True and not g.is_moving()  # blocking: returns with the fingers at rest
    assert abs(g.opening() - STROKE) < g.DETECT_MARGIN and not g.object_detected()  # nothing in free air
    assert g.close() is True and g.opening() < g.DETECT_MARGIN and not g.object_detected()
    assert g.open(blocking=False) and g.is_moving()


def test_a_finger_pressing_on_an_object_is_not_moving():
    """The Robotiq reports OBJ 1/2 (stopped by contact) for fingers pressed on an object even while
    they creep; only a finger that touches nothing and moves faster than MOVING_SPEED is moving."""
    from types import SimpleNamespace

    from lyrn_runtime.sim.gripper import SimGripper

    contacts = []
    p = SimpleNamespace(getContactPoints=lambda **kw: list(contacts))
    drive = SimpleNamespace(speed=lambda: 3e-3, opening=lambda: 0.02)
    scene = SimpleNamespace(p=p, client=0, robot_id=1, finger_joints=(7, 8), gripper=drive, time=1.0)
    g = SimGripper(scene)
    assert g.is_moving()  # creeping in free space
    far = (0, 1, 5, 7, -1, None, None, None, 1e-3)  # bodyB 5, 1 mm away
    contacts.append(far)
    assert g.is_moving()
    self_contact = (0, 1, 1, 7, 3, None, None, None, -1e-5)  # the robot's own link
    contacts.append(self_contact)
    assert g.is_moving()
    contacts.append((0, 1, 5, 7, -1, None, None, None, -1e-5))  # pressing on body 5
    assert not g.is_moving()
