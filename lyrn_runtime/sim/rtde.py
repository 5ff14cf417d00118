"""ur_rtde twins driving the simulated UR5 (``SimScene``), and the simulator-only controller behind them.

``SimRTDEControl`` / ``SimRTDEReceive`` / ``SimDashboardClient`` have the method names and return conventions
of ``rtde_control.RTDEControlInterface`` / ``rtde_receive.RTDEReceiveInterface`` /
``dashboard_client.DashboardClient``, each method on the interface that has it on the real arm, so code run
on the simulator runs on the arm. ``SimRobot`` is the simulated controller they share; what only a simulator
can do (``reset()``, an injected protective stop, the stop counters) is on it, not on the twins.
``connect_sim`` returns all of them and the gripper as a ``SimConnection``. Behaviour, by design:
- time is simulated: ``initPeriod()`` returns the simulated time and ``waitPeriod(t_start)`` advances the
  physics by one control period (``1/frequency``: 500 Hz default, 125 Hz for a CB3) instead of sleeping;
- ``speedJ`` ramps each joint towards the commanded velocity at ``acceleration`` rad/s^2 (bounded by
  ``QDD_MAX``) and clamps it to ``QD_MAX`` (3.15 rad/s); it returns False while the arm is stopped;
- protective stop: a contact of the arm or gripper with the table or with itself stops the arm at once and
  ends the control script (``receive.isProtectiveStopped()``, ``getSafetyMode()`` 3); ``speedJ``/``moveJ``
  return False until the dashboard's ``unlockProtectiveStop()``, which the controller refuses within
  ``RTDEConfig.unlock_delay`` (5 s) of the stop (a ``RuntimeError``, as ur_rtde raises), and then
  ``control.reuploadScript()``;
- watchdog: after ``setWatchdog(min_frequency)``, a gap longer than ``1/min_frequency`` between
  ``kickWatchdog()`` calls stops the arm and the control script: ``speedJ`` returns False until
  ``reuploadScript()``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from lyrn_runtime.kinematics import QD_MAX, QDD_MAX, T_FLANGE_TCP, forward_kinematics
from lyrn_runtime.se3 import pose_to_rtde
from lyrn_runtime.sim.gripper import SimGripper
from lyrn_runtime.sim.scene import SimScene
from lyrn_runtime.sim.ur5 import JOINT_EFFORT

_NEG_QD_MAX = -QD_MAX
_QDD_LIMIT = float(QDD_MAX[0])  # rad/s^2, the bound on a speedJ acceleration

#: rad, max joint error at which a blocking ``moveJ`` has arrived (at rest). The joint motors come to rest
#: up to ~1.1e-4 rad short of a target under gravity, so a 1e-4 tolerance never arrived (calibrate --physics
#: timed out on its first view); 5e-4 rad is 0.3 mm at 0.6 m.
MOVEJ_TOLERANCE = 5e-4


@dataclass(frozen=True)
class RTDEConfig:
    frequency: float = 500.0  # Hz, control period of waitPeriod
    stop_deceleration: float = 10.0  # rad/s^2 used by watchdog stops
    contact_depth: float = 1e-4  # m: a contact with a normal force, or deeper than this, is a protective stop
    unlock_delay: float = 5.0  # s a protective stop lasts before the dashboard may unlock it (UR controller)

    def __post_init__(self):
        if self.frequency not in (125.0, 500.0) and not (1.0 <= self.frequency <= 1000.0):
            raise ValueError(
                f"frequency must be in [1, 1000] Hz (125 or 500 like a UR), got {self.frequency}"
            )
        if not (0.0 < self.stop_deceleration <= 40.0):
            raise ValueError(f"stop_deceleration must be in (0, 40] rad/s^2, got {self.stop_deceleration}")
        if not (0.0 <= self.unlock_delay <= 60.0):
            raise ValueError(f"unlock_delay must be in [0, 60] s, got {self.unlock_delay}")


class RobotMode(IntEnum):
    """``RTDEReceiveInterface.getRobotMode()`` values (UR RTDE ``robot_mode``)."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7


class SafetyMode(IntEnum):
    """``RTDEReceiveInterface.getSafetyMode()`` values (UR RTDE ``safety_mode``) the simulator reports."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3


class SimRobot:
    """The simulated controller shared by the twins and the gripper; simulator-only, no ur_rtde counterpart.

    ``period`` (s), ``n_protective_stops`` (stops raised by contacts), ``stop_reason``; ``reset()`` clears
    every stop (a fresh controller); ``trigger_protective_stop(reason)`` stops the arm as a contact would."""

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
        self.t_protective_stop = -np.inf  # simulated time of the last protective stop
        self.program_running = True  # the control script (ended by a protective stop or the watchdog)
        self.stop_reason = ""
        self.watchdog_period: float | None = None
        self.last_kick = self.scene.time
        self.watchdog_tripped = False
        self.n_protective_stops = 0
        self._drive()

    def trigger_protective_stop(self, reason: str) -> None:
        """Stop the arm at once and end the control script, as a contact does (not counted in
        ``n_protective_stops``)."""
        if not self.protective_stop:
            self._protective_stop(reason)

    def _protective_stop(self, reason: str) -> None:
        self.protective_stop, self.stop_reason = True, reason
        self.t_protective_stop = self.scene.time
        self.program_running = False
        self.qd_cmd[:] = 0.0
        self.qd_target[:] = 0.0

    # --- motion ------------------------------------------------------------------------------------
    @property
    def stopped(self) -> bool:
        return self.protective_stop or not self.program_running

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
                    self.program_running = False
                    self.qd_target = np.zeros(6)
                    self.accel = self.cfg.stop_deceleration
            dv = self.accel * self.period
            # np.minimum(np.maximum(.)) is np.clip's result at a third of its per-call cost (6 values, every
            # 2 ms period)
            self.qd_cmd = self.qd_cmd + np.minimum(np.maximum(self.qd_target - self.qd_cmd, -dv), dv)
            if self.protective_stop:
                self.qd_cmd[:] = 0.0
            for _ in range(self.substeps):
                self._drive()
                self.scene.step(1)
                if not self.protective_stop and self._unsafe_contact():
                    self._protective_stop(self._last_contact)
                    self.n_protective_stops += 1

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

    def set_velocity(self, qd: np.ndarray, acceleration) -> bool:
        """Ramp towards ``qd`` (6,) rad/s at ``acceleration`` rad/s^2 (a scalar, or (6,) per joint)."""
        if self.stopped:
            return False
        qd = np.asarray(qd, float).reshape(6)
        if not np.isfinite(qd).all():
            raise ValueError(f"speedJ: non-finite joint speed {qd}")
        self.qd_target = np.minimum(np.maximum(qd, _NEG_QD_MAX), QD_MAX)  # np.clip's values (see advance)
        if np.ndim(acceleration) == 0:
            self.accel = min(max(float(acceleration), 1e-3), _QDD_LIMIT)
        else:
            self.accel = np.minimum(np.maximum(np.asarray(acceleration, float), 1e-3), _QDD_LIMIT)
        return True


class SimRTDEControl:
    """``RTDEControlInterface`` of the simulated UR5 (see the module docstring for semantics)."""

    def __init__(self, scene: SimScene, frequency: float = 500.0, robot: SimRobot | None = None):
        self._sim = robot or SimRobot(scene, RTDEConfig(frequency=frequency))
        self.scene = scene

    # motion
    def speedJ(self, qd, acceleration: float = 0.5, time: float = 0.0) -> bool:
        """Joint velocity command (6,) rad/s, ramped at ``acceleration`` rad/s^2; False while stopped.

        Returns at once, like ur_rtde (``time`` is accepted for compatibility; time advances in
        ``waitPeriod``)."""
        return self._sim.set_velocity(qd, acceleration)

    def speedStop(self, a: float = 10.0) -> bool:
        """Decelerate all joints to rest at ``a`` rad/s^2 (the motion completes in later periods)."""
        self._sim.qd_target = np.zeros(6)
        self._sim.accel = float(np.clip(a, 1e-3, QDD_MAX[0]))
        return True

    def moveJ(self, q, speed: float = 1.05, acceleration: float = 1.4, asynchronous: bool = False) -> bool:
        """Blocking joint move to ``q`` (6,) rad at up to ``speed`` rad/s; False if stopped or not reached."""
        q = np.asarray(q, float).reshape(6)
        r = self._sim
        t_end = self.scene.time + 30.0
        while self.scene.time < t_end:
            if r.stopped:
                return False
            err = q - self.scene.get_q()
            if np.max(np.abs(err)) < MOVEJ_TOLERANCE and np.max(np.abs(self.scene.get_qd())) < 1e-3:
                self.speedStop(acceleration)
                return True
            # along the joint-space line, as the UR's moveJ: the joint furthest from its target sets a speed
            # that can still brake at ``acceleration``, the others move in proportion so all arrive together
            lead = float(np.max(np.abs(err)))
            v_lead = min(np.sqrt(2 * acceleration * lead) * 0.9, speed, 8.0 * lead + 1e-6)
            qd = err / lead * v_lead if lead > 0 else np.zeros(6)
            # each joint ramps by its share of the lead's motion, so they stay on the line; a joint
            # faster than its target (a move begun in motion) brakes at the full acceleration
            share = np.abs(err) / lead if lead > 0 else np.ones(6)
            accel = acceleration * np.maximum(share, 1e-3)
            accel[np.abs(qd) < np.abs(r.qd_cmd)] = acceleration
            r.set_velocity(qd, accel)
            r.last_kick = self.scene.time  # a blocking call keeps the watchdog quiet, as on the robot
            r.advance(1)
        return False

    # timing
    def initPeriod(self) -> float:
        """Start of a control period (simulated time, s)."""
        return self.scene.time

    def waitPeriod(self, t_start: float) -> None:
        """Advance the simulation to the end of the period that began at ``t_start``."""
        n = max(0, int(round((t_start + self._sim.period - self.scene.time) / self._sim.period)))
        self._sim.advance(n)

    # safety
    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        if not (0.0 < min_frequency <= self._sim.cfg.frequency):
            raise ValueError(
                f"min_frequency must be in (0, {self._sim.cfg.frequency}] Hz, got {min_frequency}"
            )
        self._sim.watchdog_period = 1.0 / min_frequency
        self._sim.last_kick = self.scene.time
        return True

    def kickWatchdog(self) -> bool:
        self._sim.last_kick = self.scene.time
        return True

    def reuploadScript(self) -> bool:
        """Restart the control script after a watchdog stop or an unlocked protective stop (clears the
        watchdog); False while the protective stop holds."""
        if self._sim.protective_stop:
            return False
        self._sim.watchdog_tripped = False
        self._sim.watchdog_period = None
        self._sim.program_running = True
        return True

    def isProgramRunning(self) -> bool:
        return self._sim.program_running

    def isConnected(self) -> bool:
        return True

    def stopScript(self) -> None:
        self.speedStop()

    def disconnect(self) -> None:
        self.speedStop()


class SimRTDEReceive:
    """``RTDEReceiveInterface`` of the simulated UR5 (state read from PyBullet); ``robot`` None: no stops."""

    def __init__(self, scene: SimScene, robot: SimRobot | None = None, tcp: np.ndarray = T_FLANGE_TCP):
        self.scene, self._sim, self.tcp = scene, robot, np.asarray(tcp, float)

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
        return bool(self._sim and self._sim.protective_stop)

    def isEmergencyStopped(self) -> bool:
        """Always False: the simulator has no emergency-stop button."""
        return False

    def getRobotMode(self) -> int:
        """``RobotMode.RUNNING``: the simulated arm is always powered with its brakes released."""
        return int(RobotMode.RUNNING)

    def getSafetyMode(self) -> int:
        return int(SafetyMode.PROTECTIVE_STOP if self.isProtectiveStopped() else SafetyMode.NORMAL)

    def isConnected(self) -> bool:
        return True

    def disconnect(self) -> None:
        pass


class SimDashboardClient:
    """``DashboardClient`` of the simulated UR5: the dashboard server's calls that matter to a reaching loop.

    Like ur_rtde's, the client must ``connect()`` before a command. ``unlockProtectiveStop()`` raises
    ``RuntimeError`` when the stop is younger than ``RTDEConfig.unlock_delay``; the arm then still needs
    ``RTDEControlInterface.reuploadScript()``. Power and brakes are always on in the simulator, and it shows
    no popups, so ``powerOn``, ``brakeRelease``, ``closePopup`` and ``closeSafetyPopup`` change nothing."""

    def __init__(self, robot: SimRobot, hostname: str = "sim", port: int = 29999):
        self._sim, self.hostname, self.port = robot, hostname, port
        self._connected = False

    def connect(self, timeout_ms: int = 2000) -> None:
        self._connected = True

    def isConnected(self) -> bool:
        return self._connected

    def disconnect(self) -> None:
        self._connected = False

    def _require(self) -> None:
        if not self._connected:
            raise RuntimeError("Dashboard client is not connected: call connect() first")

    def unlockProtectiveStop(self) -> None:
        self._require()
        r = self._sim
        if r.protective_stop and r.scene.time - r.t_protective_stop < r.cfg.unlock_delay:
            raise RuntimeError(
                "Unlock protective stop failure: Cannot unlock protective stop until "
                f"{r.cfg.unlock_delay:g}s after occurrence. Always inspect cause of protective stop before "
                "unlocking"
            )
        r.protective_stop = False

    def closeSafetyPopup(self) -> None:
        self._require()

    def closePopup(self) -> None:
        self._require()

    def powerOn(self) -> None:
        self._require()

    def brakeRelease(self) -> None:
        self._require()

    def robotmode(self) -> str:
        self._require()
        return f"Robotmode: {RobotMode.RUNNING.name}"

    def safetymode(self) -> str:
        self._require()
        return f"Safetymode: {SafetyMode.PROTECTIVE_STOP.name if self._sim.protective_stop else 'NORMAL'}"

    def safetystatus(self) -> str:
        self._require()
        return f"Safetystatus: {SafetyMode.PROTECTIVE_STOP.name if self._sim.protective_stop else 'NORMAL'}"


@dataclass
class SimConnection:
    """What ``connect_sim`` opens on one simulated controller: the ur_rtde twins ``control``, ``receive`` and
    ``dashboard`` (connected), the ``gripper``, and ``sim``, the simulator-only ``SimRobot`` (control period,
    ``reset()``, stop counters and reasons, injected stops) that code meant for the real arm must not use."""

    control: SimRTDEControl
    receive: SimRTDEReceive
    dashboard: SimDashboardClient
    gripper: SimGripper
    sim: SimRobot


def connect_sim(scene: SimScene, frequency: float = 500.0) -> SimConnection:
    """The twins and the gripper of one new simulated controller at ``frequency`` Hz."""
    robot = SimRobot(scene, RTDEConfig(frequency=frequency))
    dashboard = SimDashboardClient(robot)
    dashboard.connect()
    control, receive = SimRTDEControl(scene, robot=robot), SimRTDEReceive(scene, robot)
    return SimConnection(control, receive, dashboard, SimGripper(scene, robot), robot)
