"""The ground-truth cLf controller behind ``--oracle``: the same momentum, gain, clamps, statuses and step
contract as the network ``Policy``, following the real goal frames instead of the network's (V, u)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from lyrn_runtime.command import Command, check_q
from lyrn_runtime.control import ControlConfig
from lyrn_runtime.control_state import ControlState
from lyrn_runtime.preprocess import check_frame


class OraclePolicy:
    """Follows the ground-truth cLf control (the ``--oracle`` mode) with the same momentum, gain, clamps and
    statuses as ``Policy``. ``goals()`` returns the current goal frames ``T_base_goal`` (4, 4); the image is
    only checked, not used.

    By default (``approach=0``) it follows the real goals directly, choosing the min-V mug each frame, as the
    network does: the approach-shaped cLf (``lyapunov.DEFAULT_CLF``) already aligns the tcp over the mug
    before it descends. Optional pre-grasp waypoint: with ``approach > 0`` the oracle first follows the goal
    ``approach`` m above each goal (along the goal's -z), and once that V drops below ``approach_V`` it
    follows the mug's real goal down into the cavity (needed with the paper's unshaped cLf, whose straight
    path lets the fingers hit the rim).
    ``Command.clf`` is always V of the real goal of the followed mug.
    """

    def __init__(
        self,
        goals: Callable[[], Sequence[np.ndarray]],
        tcp: np.ndarray | None = None,
        control: ControlConfig | None = None,
        approach: float = 0.0,
        approach_V: float = 2e-4,
    ):
        from lyrn_runtime.kinematics import T_FLANGE_TCP

        if not 0.0 <= approach <= 0.3:
            raise ValueError(f"approach must be in [0, 0.3] m, got {approach}")
        self.goals = goals
        self.tcp = T_FLANGE_TCP if tcp is None else np.asarray(tcp, float)
        self.control = control if control is not None else ControlConfig()
        self.approach, self.approach_V = float(approach), float(approach_V)
        self._state = ControlState(self.control)
        self.T_flange_tcp = self.tcp
        self.reset()

    def reset(self) -> None:
        self._state.reset()
        self._descending: int | None = None  # mug index once the approach point was reached

    def _lifted(self, T: np.ndarray) -> np.ndarray:
        A = np.array(T, float)
        A[:3, 3] -= self.approach * A[:3, 2]
        return A

    def step(self, image_bgr: np.ndarray | None, q: np.ndarray, dt: float | None = None) -> Command:
        """One step under the same contract as ``Policy.step`` (never raises; bounded, finite commands)."""
        return self._state.guarded_step(lambda dt_used, qd_sent, t0: self._step(image_bgr, q, dt_used), dt,
                                        on_error=self._forget_descent)

    def _forget_descent(self) -> None:
        self._descending = None

    def _step(self, image_bgr: np.ndarray | None, q: np.ndarray, dt: float) -> Command:
        from lyrn_runtime.lyapunov import clf_control

        q_ok, why = check_q(q)
        if why is None and image_bgr is not None:
            why = check_frame(image_bgr)
        if why is not None:
            self._descending = None
            return self._state.stop(why)
        goals = [np.asarray(T, float) for T in self.goals()]
        if not goals:
            return self._state.advance(None, None, dt)
        real = [clf_control(q_ok, T, tcp=self.tcp) for T in goals]
        Vs = np.array([v for v, _ in real])
        if self.approach <= 0:
            k, u = int(np.argmin(Vs)), real[int(np.argmin(Vs))][1]
        elif self._descending is not None and self._descending < len(goals):
            k = self._descending
            u = real[k][1]
        else:
            pre = [clf_control(q_ok, self._lifted(T), tcp=self.tcp) for T in goals]
            Va = np.array([v for v, _ in pre])
            k = int(np.argmin(Va))
            u = pre[k][1]
            if Va[k] < self.approach_V:
                self._descending = k
        return self._state.advance(
            np.asarray(u, float),
            float(Vs[k]),
            dt,
            n_cells=len(goals),
            clusters=len(goals),
            chosen=k,
            cluster_V=Vs,
        )
