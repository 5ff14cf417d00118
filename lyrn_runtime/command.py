"""What one policy step returns: ``Command`` with its typed ``Status`` and recovery ``Phase``, and the
check of the joint angles every policy applies first (``check_q``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from lyrn_runtime.kinematics import Q_MAX, Q_MIN


class Status(str, Enum):
    """``Command.status`` (str-valued: compares equal to, and serialises as, its value)."""

    TRACKING = "tracking"  # following a target
    NO_TARGET = "no_target"  # no cell above the IoC threshold: the command decays to zero
    CONVERGED = "converged"  # the reach is over: zero command; stop the arm and grasp
    STOPPED = "stopped"  # bad input or an internal fault: zero command; stop the arm (reason says why)

    __str__ = str.__str__
    __format__ = str.__format__


class Phase(str, Enum):
    """``Command.phase``: the blocked-motion recovery's phase while it drives the command."""

    LIFTING = "lifting"
    NO_DESCENT = "no descent"

    __str__ = str.__str__
    __format__ = str.__format__


LIFTING, NO_DESCENT = Phase.LIFTING, Phase.NO_DESCENT


@dataclass
class Command:
    """One policy step's output. ``qd`` is what to send with ``speedJ``."""

    qd: np.ndarray  # (6,) rad/s joint velocity command (zeros unless tracking or decaying)
    clf: float | None  # predicted cLf value V of the followed cluster (None without a target)
    status: Status  # tracking | no_target | converged | stopped
    reason: str = ""  # why (always set for stopped)
    phase: Phase | None = None  # the blocked-motion recovery's phase, None when it is idle
    dt: float = 0.0  # s, the step period the acceleration clamp used (ControlConfig.dt when dt was bad)
    n_cells: int = 0  # cells with IoC > threshold
    clusters: int = 0  # clusters among them
    chosen: int | None = None  # index of the followed cluster
    u_hat: np.ndarray | None = None  # (6,) rad/s raw mean u of the followed cluster (before momentum)
    cluster_V: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,) mean V per cluster
    cells: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))  # (n, 2) (row, col)
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (n,) cluster per cell
    timings: dict = field(default_factory=dict)  # stage -> seconds (preprocess, inference, postprocess, ...)


def check_q(q) -> tuple[np.ndarray | None, str | None]:
    """``(q (6,) float64, None)`` when usable, else ``(None, reason)``."""
    try:
        a = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError) as e:
        return None, f"q is not numeric: {e}"
    if a.shape != (6,):
        return None, f"q must have shape (6,) rad, got {a.shape}"
    if not np.all(np.isfinite(a)):
        return None, f"q contains NaN or inf: {a.tolist()}"
    out = (a < Q_MIN) | (a > Q_MAX)
    if np.any(out):
        i = int(np.argmax(out))
        return None, (f"q[{i}] = {a[i]:.4g} rad is outside the UR5 joint range "
                      f"[{Q_MIN[i]:.4g}, {Q_MAX[i]:.4g}]")
    return a, None


def recovery_reason(phase: Phase, frames_left: int) -> str:
    return f"blocked-motion recovery: {phase.value} ({frames_left} frames left)"


def recovery_phase(cmd: Command) -> Phase | None:
    """``Phase.LIFTING`` or ``Phase.NO_DESCENT`` while the blocked-motion recovery drives ``cmd``, else
    None."""
    return cmd.phase
