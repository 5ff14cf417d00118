"""ur_rtde-style control, receive and gripper objects driving the simulated UR5 (``SimScene``).

Same method names and return conventions as ``rtde_control.RTDEControlInterface`` /
``rtde_receive.RTDEReceiveInterface``, so the runtime loop can take either. Differences, by design:
- time is simulated: ``initPeriod()`` returns the simulated time and ``waitPeriod(t_start)`` advances the
  physics by one control period (``1/frequency``: 500 Hz default, 125 Hz for a CB3) instead of sleeping;
- ``speedJ`` ramps each joint towards the commanded velocity at ``acceleration`` rad/s^2 (bounded by
  ``QDD_MAX``) and clamps it to ``QD_MAX`` (3.15 rad/s); it returns False while the arm is stopped;
- protective stop: a contact of the arm or gripper with the table or with itself stops the arm at
  once; ``speedJ``/``moveJ`` return False until ``unlockProtectiveStop()`` (a dashboard call on the
  real robot) or ``reset()``;
- watchdog: after ``setWatchdog(min_frequency)``, a gap longer than ``1/min_frequency`` between
  ``kickWatchdog()`` calls stops the arm, and ``speedJ`` returns False until ``reuploadScript()``
  (the real control script is stopped by its watchdog the same way).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyrn_runtime.kinematics import QD_MAX, QDD_MAX, T_FLANGE_TCP, forward_kinematics
from lyrn_runtime.se3 import pose_to_rtde
from lyrn_runtime.sim.scene import SimScene
from lyrn_runtime.sim.ur5 import JOINT_EFFORT


@dataclass(frozen=True)
class RTDEConfig:
    frequency: float = 500.0  # Hz, control period of waitPeriod
    stop_deceleration: float = 10.0  # rad/s^2 used by watchdog stops
    contact_depth: float = 1e-4  # m: a contact with a normal force, or deeper than this, is a protective stop

    def __post_init__(self):
        if self.frequency not in (125.0, 500.0) and not (1.0 <= self.frequency <= 1000.0):
            raise ValueError(
                f"frequency must be in [1, 1000] Hz (125 or 500 like a UR), got {self.frequency}"
            )
        if not (0.0 < self.stop_deceleration <= 40.0):
            raise ValueError(f"stop_deceleration must be in (0, 40] rad/s^2, got {self.stop_deceleration}")


class SimRobot:
    """The simulated controller shared by the control, receive and gripper objects."""

    def __init__(self, scene: SimScene, config: RTDEConfig | None = None):
        self.scene, self.cfg = scene, config or RTDEConfig()
        self.period = 1.0 / self.cfg.frequency
        self.substeps = max(1, int(round(self.period / scene.config.time_step)))
        self.reset()

    def reset(self) -> None:
        """Clear stops and the watchdog, hold the current configuration."""
        self.qd_cmd = np.zeros(6)  # rad/s, velocity sent to the motors (after ramp)
        self.qd_target = np.zeros(6)
        self.accel = float(QDD_MAX[0])
        self.protective_stop = False
        self.stop_reason = ""
        self.watchdog_period: float | None = None
        self.last_kick = self.scene.time
        self.watchdog_tripped = False
        self.n_protective_stops = 0
        self._drive()

    # --- motion ------------------------------------------------------------------------------------
    @property
    def stopped(self) -> bool:
        return self.protective_stop or self.watchdog_tripped

    def _drive(self) -> None:
        s = self.scene
        s.p.setJointMotorControlArray(
            s.robot_id,
            s.arm_joints,
            s.p.VELOCITY_CONTROL,
            targetVelocities=self.qd_cmd.tolist(),
            forces=list(JOINT_EFFORT),
            physicsClientId=s.client,
        )

    def advance(self, n_periods: int = 1) -> None:
        """Advance simulated time by ``n_periods`` control periods (velocity ramp, physics, safety)."""
        for _ in range(n_periods):
            if self.watchdog_period is not None and not self.watchdog_tripped:
                if self.scene.time - self.last_kick > self.watchdog_period + 1e-9:
                    self.watchdog_tripped, self.stop_reason = True, "watchdog"
                    self.qd_target = np.zeros(6)
                    self.accel = self.cfg.stop_deceleration
            dv = self.accel * self.period
            self.qd_cmd = self.qd_cmd + np.clip(self.qd_target - self.qd_cmd, -dv, dv)
            if self.protective_stop:
                self.qd_cmd[:] = 0.0
            for _ in range(self.substeps):
                self._drive()
                self.scene.step(1)
                if not self.protective_stop and self._unsafe_contact():
                    self.protective_stop, self.stop_reason = True, self._last_contact
                    self.n_protective_stops += 1
                    self.qd_cmd[:] = 0.0
                    self.qd_target[:] = 0.0

    def _unsafe_contact(self) -> bool:
        s, depth = self.scene, -self.cfg.contact_depth
        for pt in s.p.getContactPoints(s.robot_id, s.table_id, physicsClientId=s.client):
            if pt[3] != -1 and (pt[8] < depth or pt[9] > 1e-6):
                self._last_contact = f"contact of link {pt[3]} with the table"
                return True
        for pt in s.p.getContactPoints(s.robot_id, s.robot_id, physicsClientId=s.client):
            if pt[8] < depth or pt[9] > 1e-6:
                self._last_contact = f"self-contact of links {pt[3]} and {pt[4]}"
                return True
        return False

    def set_velocity(self, qd: np.ndarray, acceleration: float) -> bool:
        if self.stopped:
            return False
        qd = np.asarray(qd, float).reshape(6)
        if not np.all(np.isfinite(qd)):
            raise ValueError(f"speedJ: non-finite joint speed {qd}")
        self.qd_target = np.clip(qd, -QD_MAX, QD_MAX)
        self.accel = float(np.clip(acceleration, 1e-3, QDD_MAX[0]))
        return True


class SimRTDEControl:
    """``RTDEControlInterface`` of the simulated UR5 (see the module docstring for semantics)."""

    def __init__(self, scene: SimScene, frequency: float = 500.0, robot: SimRobot | None = None):
        self.robot = robot or SimRobot(scene, RTDEConfig(frequency=frequency))
        self.scene = scene

    # motion
    def speedJ(self, qd, acceleration: float = 0.5, time: float = 0.0) -> bool:
        """Joint velocity command (6,) rad/s, ramped at ``acceleration`` rad/s^2; False while stopped.

        Returns at once, like ur_rtde (``time`` is accepted for compatibility; time advances in
        ``waitPeriod``)."""
        return self.robot.set_velocity(qd, acceleration)

    def speedStop(self, a: float = 10.0) -> bool:
        """Decelerate all joints to rest at ``a`` rad/s^2 (the motion completes in later periods)."""
        self.robot.qd_target = np.zeros(6)
        self.robot.accel = float(np.clip(a, 1e-3, QDD_MAX[0]))
        return True

    def moveJ(self, q, speed: float = 1.05, acceleration: float = 1.4, asynchronous: bool = False) -> bool:
        """Blocking joint move to ``q`` (6,) rad at up to ``speed`` rad/s; False if stopped or not reached."""
        q = np.asarray(q, float).reshape(6)
        r = self.robot
        t_end = self.scene.time + 30.0
        while self.scene.time < t_end:
            if r.stopped:
                return False
            err = q - self.scene.get_q()
            if np.max(np.abs(err)) < 1e-4 and np.max(np.abs(self.scene.get_qd())) < 1e-3:
                self.speedStop(acceleration)
                return True
            # speed profile that can still brake at ``acceleration`` (scaled so all joints arrive together)
            v = np.sqrt(2 * acceleration * np.abs(err)) * 0.9
            v = np.minimum(np.minimum(v, speed), 8.0 * np.abs(err) + 1e-6)
            r.set_velocity(np.sign(err) * v, acceleration)
            r.last_kick = self.scene.time  # a blocking call keeps the watchdog quiet, as on the robot
            r.advance(1)
        return False

    # timing
    def initPeriod(self) -> float:
        """Start of a control period (simulated time, s)."""
        return self.scene.time

    def waitPeriod(self, t_start: float) -> None:
        """Advance the simulation to the end of the period that began at ``t_start``."""
        n = max(0, int(round((t_start + self.robot.period - self.scene.time) / self.robot.period)))
        self.robot.advance(n)

    # safety
    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        if not (0.0 < min_frequency <= self.robot.cfg.frequency):
            raise ValueError(
                f"min_frequency must be in (0, {self.robot.cfg.frequency}] Hz, got {min_frequency}"
            )
        self.robot.watchdog_period = 1.0 / min_frequency
        self.robot.last_kick = self.scene.time
        return True

    def kickWatchdog(self) -> bool:
        self.robot.last_kick = self.scene.time
        return True

    def reuploadScript(self) -> bool:
        """Restart the control script after a watchdog stop (clears the watchdog)."""
        self.robot.watchdog_tripped = False
        self.robot.watchdog_period = None
        return True

    def unlockProtectiveStop(self) -> bool:
        """Clear a protective stop (the dashboard's ``unlockProtectiveStop`` on the real robot)."""
        self.robot.protective_stop = False
        return True

    def reset(self) -> None:
        """Clear every stop and the watchdog (a fresh connection)."""
        self.robot.reset()

    def isProtectiveStopped(self) -> bool:
        return self.robot.protective_stop

    def isProgramRunning(self) -> bool:
        return not self.robot.watchdog_tripped

    def isConnected(self) -> bool:
        return True

    def stopScript(self) -> None:
        self.speedStop()

    def disconnect(self) -> None:
        self.speedStop()


class SimRTDEReceive:
    """``RTDEReceiveInterface`` of the simulated UR5 (state read from PyBullet)."""

    def __init__(self, scene: SimScene, robot: SimRobot | None = None, tcp: np.ndarray = T_FLANGE_TCP):
        self.scene, self.robot, self.tcp = scene, robot, np.asarray(tcp, float)

    def getActualQ(self) -> list[float]:
        return self.scene.get_q().tolist()

    def getActualQd(self) -> list[float]:
        return self.scene.get_qd().tolist()

    def getActualTCPPose(self) -> list[float]:
        """(x, y, z, rx, ry, rz): tcp position (m) and rotation vector (rad) in the base frame."""
        return list(pose_to_rtde(forward_kinematics(self.scene.get_q(), self.tcp)))

    def getTimestamp(self) -> float:
        return float(self.scene.time)

    def isProtectiveStopped(self) -> bool:
        return bool(self.robot and self.robot.protective_stop)

    def isConnected(self) -> bool:
        return True

    def disconnect(self) -> None:
        pass


class SimGripper:
    """Two-finger gripper with ``open()`` / ``close()``; blocking calls advance the simulation."""

    def __init__(self, scene: SimScene, robot: SimRobot | None = None):
        self.scene, self.robot = scene, robot

    def _wait(self, timeout: float) -> None:
        if self.robot is None:
            self.scene.step(int(round(timeout / self.scene.config.time_step)))
            return
        still, t_end = 0, self.scene.time + timeout
        while self.scene.time < t_end and still < 25:
            self.robot.last_kick = self.scene.time
            prev = self.scene.gripper.opening()
            self.robot.advance(1)
            still = still + 1 if abs(self.scene.gripper.opening() - prev) < 2e-6 else 0

    def open(self, blocking: bool = True, timeout: float = 1.0) -> None:
        """Spread the fingers (against a mug's inner wall when they are in the cavity)."""
        self.scene.gripper.open()
        if blocking:
            self._wait(timeout)

    def close(self, blocking: bool = True, timeout: float = 1.0) -> None:
        self.scene.gripper.close()
        if blocking:
            self._wait(timeout)

    def opening(self) -> float:
        """Finger travel from closed, m per finger."""
        return self.scene.gripper.opening()


def connect_sim(
    scene: SimScene, frequency: float = 500.0
) -> tuple[SimRTDEControl, SimRTDEReceive, SimGripper]:
    """A control/receive/gripper triple sharing one simulated controller."""
    robot = SimRobot(scene, RTDEConfig(frequency=frequency))
    return SimRTDEControl(scene, robot=robot), SimRTDEReceive(scene, robot), SimGripper(scene, robot)
