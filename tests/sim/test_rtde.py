import numpy as np
import pytest

pytest.importorskip("pybullet")

from lyrn_runtime.kinematics import Q_HOME, T_FLANGE_TCP, forward_kinematics  # noqa: E402
from lyrn_runtime.se3 import pose_to_rtde  # noqa: E402
from lyrn_runtime.sim.rtde import connect_sim  # noqa: E402


def _fresh(scene, q=Q_HOME):
    scene.reset(2, n_mugs=1, n_clutter=0)
    scene.set_q(q)
    return connect_sim(scene)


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
    ctrl, recv, _ = _fresh(scene)
    stopped = False
    for _ in range(1500):  # shoulder lift down until the arm hits the table
        t0 = ctrl.initPeriod()
        if not ctrl.speedJ([0, 1.0, 0, 0, 0, 0], 5.0):
            stopped = True
            break
        ctrl.waitPeriod(t0)
    assert stopped and ctrl.isProtectiveStopped() and recv.isProtectiveStopped()
    for _ in range(25):
        ctrl.waitPeriod(ctrl.initPeriod())
    assert np.abs(recv.getActualQd()).max() < 0.05
    assert not ctrl.speedJ([0, -0.5, 0, 0, 0, 0], 5.0)
    ctrl.unlockProtectiveStop()
    assert ctrl.speedJ([0, -0.5, 0, 0, 0, 0], 5.0)


def test_protective_stop_on_self_contact(scene):
    ctrl, recv, _ = _fresh(scene)
    stopped = False
    for _ in range(1500):  # fold the forearm back over the shoulder until the wrist hits it
        t0 = ctrl.initPeriod()
        if not ctrl.speedJ([0, 0, -3.0, 0, 0, 0], 10.0):
            stopped = True
            break
        ctrl.waitPeriod(t0)
    assert stopped and "self" in ctrl.robot.stop_reason


def test_movej_reaches_target(scene):
    ctrl, recv, _ = _fresh(scene)
    target = Q_HOME + np.array([0.2, -0.1, 0.1, 0.1, -0.2, 0.3])
    assert ctrl.moveJ(target, 1.0, 2.0)
    np.testing.assert_allclose(recv.getActualQ(), target, atol=2e-3)
