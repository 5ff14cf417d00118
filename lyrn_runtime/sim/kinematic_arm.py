"""A kinematic UR5 behind the ur_rtde method names: the commanded joint velocity is integrated exactly,
``q += period * qd``, with no dynamics, no ramp and no physics step (the data generator's rollout model).

``KinematicArm(scene, period)`` is both the control and the receive interface that ``LoopRunner`` drives
(``speedJ``, ``speedStop``, ``initPeriod``, ``waitPeriod``, ``setWatchdog``, ``kickWatchdog``;
``getActualQ``, ``getTimestamp``), so closed-loop collection (``lyrn_train.dagger``) runs the same loop as
the evaluation on the physics twins of ``lyrn_runtime.sim.rtde``. Time is ``periods * period`` s from the
construction (set on ``scene.time``, the scene camera's clock, whose cached frame is dropped), not a running
sum, so a camera at ``1 / period`` fps serves a new frame on every period. A command whose next state puts
the arm in collision (``scene.in_collision``) is refused like a protective stop: ``speedJ`` returns False,
the arm stays where it was, ``collided`` is set, and every later ``speedJ`` is refused too.
"""

from __future__ import annotations

import numpy as np

from lyrn_runtime.kinematics import QD_MAX


class KinematicArm:
    """ur_rtde-style control and receive interface of a kinematically integrated arm (module doc)."""

    def __init__(self, scene, period: float):
        if not 0.0 < float(period) <= 1.0:
            raise ValueError(f"period must be in (0, 1] s, got {period}")
        self.scene, self.period = scene, float(period)
        self.q = np.asarray(scene.get_q(), float).copy()  # (6,) rad
        self.qd = np.zeros(6)  # (6,) rad/s, the command being integrated
        self.periods = 0
        self.collided = False
        scene.time = 0.0
        scene.camera.reset()  # a frame cached at a later time would be served (then stale) otherwise

    # control
    def speedJ(self, qd, acceleration: float = 0.5, time: float = 0.0) -> bool:
        """Integrate ``qd`` (6,) rad/s (clamped to the UR5's limits) over the next period; False (and the
        arm stays) when that would put it in collision, or after such a refusal."""
        if self.collided:
            return False
        qd = np.clip(np.nan_to_num(np.asarray(qd, float).reshape(6)), -QD_MAX, QD_MAX)
        self.scene.set_q(self.q + self.period * qd)
        if self.scene.in_collision():
            self.scene.set_q(self.q)
            self.collided, self.qd = True, np.zeros(6)
            return False
        self.scene.set_q(self.q)
        self.qd = qd
        return True

    def speedStop(self, a: float = 10.0) -> bool:
        self.qd = np.zeros(6)
        return True

    def initPeriod(self) -> float:
        return float(self.scene.time)

    def waitPeriod(self, t_start: float) -> None:
        """One period: ``q += period * qd`` and the clock moves on."""
        self.q = self.q + self.period * self.qd
        self.scene.set_q(self.q)
        self.periods += 1
        self.scene.time = self.periods * self.period

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        return True

    def kickWatchdog(self) -> bool:
        return True

    # receive
    def getActualQ(self) -> list[float]:
        return self.q.tolist()

    def getTimestamp(self) -> float:
        return float(self.scene.time)
