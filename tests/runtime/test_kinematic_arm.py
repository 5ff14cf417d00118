"""The kinematic arm behind the ur_rtde names: exact integration, its clock, and collision refusal."""

import numpy as np
import pytest

pytest.importorskip("pybullet")


@pytest.fixture(scope="module")
def scene():
    from lyrn_runtime.sim.scene import SimScene

    s = SimScene()
    s.reset(3, n_mugs=1)
    yield s
    s.close()


def test_speedj_is_integrated_exactly_and_time_counts_periods(scene):
    from lyrn_runtime.kinematics import Q_HOME
    from lyrn_runtime.sim.kinematic_arm import KinematicArm

    scene.set_q(Q_HOME)
    arm = KinematicArm(scene, 0.02)
    qd = np.array([0.1, -0.05, 0.0, 0.02, 0.0, 5.0])  # the last joint above QD_MAX: clamped to 3.15
    for _ in range(7):
        t0 = arm.initPeriod()
        assert arm.speedJ(qd.tolist(), 8.0, 0.02) and arm.kickWatchdog()
        arm.waitPeriod(t0)
    want = Q_HOME + 7 * 0.02 * np.minimum(qd, 3.15)
    np.testing.assert_allclose(arm.getActualQ(), want, atol=1e-12)
    np.testing.assert_allclose(scene.get_q(), want, atol=1e-6)
    assert arm.getTimestamp() == 7 * 0.02 and scene.time == arm.getTimestamp()
    assert arm.speedStop() and not arm.collided
    t0 = arm.initPeriod()
    arm.waitPeriod(t0)
    np.testing.assert_allclose(arm.getActualQ(), want, atol=1e-12)  # stopped: no motion


def test_a_command_into_collision_is_refused_and_the_arm_stays(scene):
    from lyrn_runtime.kinematics import Q_HOME
    from lyrn_runtime.sim.kinematic_arm import KinematicArm

    scene.set_q(Q_HOME)
    arm = KinematicArm(scene, 0.02)
    down = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    down[1] = 3.0  # the shoulder swings the arm down into the table within a few periods
    refused = None
    for i in range(200):
        t0 = arm.initPeriod()
        if not arm.speedJ(down):
            refused = i
            break
        arm.waitPeriod(t0)
    assert refused is not None and arm.collided
    q_stop = np.array(arm.getActualQ())
    scene.set_q(q_stop)
    assert not scene.in_collision()  # the last accepted state is free
    assert not arm.speedJ(np.zeros(6))  # a refusal holds, like a protective stop
    t0 = arm.initPeriod()
    arm.waitPeriod(t0)
    np.testing.assert_array_equal(arm.getActualQ(), q_stop)


def test_period_is_validated(scene):
    from lyrn_runtime.sim.kinematic_arm import KinematicArm

    with pytest.raises(ValueError, match="period"):
        KinematicArm(scene, 0.0)


def test_the_clock_restarts_with_a_fresh_camera_frame(scene):
    """A frame cached at a later time is dropped: the first read after construction is stamped 0 s."""
    from lyrn_runtime.sim.kinematic_arm import KinematicArm

    scene.time = 5.0
    _, t_old = scene.camera.read()
    assert t_old == 5.0
    arm = KinematicArm(scene, 0.02)
    _, t = scene.camera.read()
    assert t == 0.0 and arm.getTimestamp() == 0.0
    arm.waitPeriod(arm.initPeriod())
    assert scene.camera.read()[1] == 0.02
