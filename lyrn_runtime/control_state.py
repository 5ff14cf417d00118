"""The per-reach control state shared by the network ``Policy`` and the ``OraclePolicy``."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import numpy as np

from lyrn_runtime.command import Command, Status
from lyrn_runtime.control import ControlConfig, blend_q, command, enforce_limits, step_period
from lyrn_runtime.recovery import MotionWindow


class ControlState:
    """Per-reach state of a policy: momentum, the last command, the convergence counters, the followed
    target (hysteresis) and the blocked-motion recovery's windows; ``advance`` runs the control law,
    ``finish`` enforces the step contract, ``stop`` and ``reset`` clear it."""

    def __init__(self, control: ControlConfig):
        self.control = control
        self.reset()

    def reset(self) -> None:
        self.u_bar = np.zeros(6)  # (6,) rad/s momentum state
        self.qd_prev = np.zeros(6)  # (6,) rad/s last command
        self.n_below = 0  # consecutive frames with V < v_converged
        self.n_settled = 0  # consecutive frames with V < v_settle and a command below qd_settle
        self.dwell: deque = deque(maxlen=max(1, self.control.k_dwell))  # (V_hat, max|qd|) per frame
        self.target = None  # (2,) grid-cell centroid of the cluster followed last (target hysteresis)
        self.motion = MotionWindow(self.control)  # blocked-motion and progress tests (recovery.py)
        self.evident = 0  # consecutive frames with an evident target (ControlConfig.confirm_frames)
        self.lift_left = 0  # frames of lifting left
        self.hover_left = 0  # frames of no-descent tracking left after the lift
        self.q_est = None  # (6,) rad joint estimate (ControlConfig.q_weight; None: take the next reading)

    def estimate_q(self, q_read: np.ndarray, qd_sent: np.ndarray, dt: float) -> np.ndarray:
        """The joints the network reads this frame (``control.blend_q``), kept for the next."""
        c = self.control
        self.q_est = blend_q(self.q_est, q_read, qd_sent, dt, c.q_weight, c.q_reset)
        return self.q_est

    def stop(self, reason: str, **kw) -> Command:
        self.reset()
        return Command(qd=np.zeros(6), clf=None, status=Status.STOPPED, reason=reason, **kw)

    def _converged(self, u_hat: np.ndarray, clf: float, reason: str, **kw) -> Command:
        """Zero command and cleared momentum: the reach is over."""
        self.u_bar, self.qd_prev = np.zeros(6), np.zeros(6)
        return Command(qd=np.zeros(6), clf=clf, status=Status.CONVERGED, u_hat=u_hat, reason=reason, **kw)

    def advance(self, u_hat: np.ndarray | None, clf: float | None, dt: float | None,
                why_none: str = "no cell above the IoC threshold", **kw) -> Command:
        """One control-law step towards ``u_hat`` (or a decay without a target, ``why_none`` saying why).
        An arm at rest (the last command exactly zero) starts only on a target evident for
        ``confirm_frames`` frames in a row; a moving arm follows its target at once."""
        cfg = self.control
        self.evident = self.evident + 1 if u_hat is not None else 0
        if u_hat is not None and self.evident < cfg.confirm_frames and not np.any(self.qd_prev):
            u_hat = None
            why_none = f"target not confirmed yet ({self.evident}/{cfg.confirm_frames} frames)"
        if u_hat is None:
            self.n_below = self.n_settled = 0
            self.dwell.clear()
            qd, self.u_bar = command(None, self.u_bar, self.qd_prev, cfg, dt)
            self.qd_prev = qd
            return Command(qd=qd, clf=None, status=Status.NO_TARGET, reason=why_none, **kw)
        self.n_below = self.n_below + 1 if cfg.v_converged > 0.0 and clf < cfg.v_converged else 0
        if self.n_below >= cfg.k_converged:
            return self._converged(u_hat, clf, f"V < {cfg.v_converged:g} for {self.n_below} frames", **kw)
        qd, self.u_bar = command(u_hat, self.u_bar, self.qd_prev, cfg, dt)
        settled = cfg.v_settle > 0.0 and clf < cfg.v_settle and float(np.max(np.abs(qd))) < cfg.qd_settle
        self.n_settled = self.n_settled + 1 if settled else 0
        if self.n_settled >= cfg.k_settle:
            reason = (f"settled: V < {cfg.v_settle:g} and max|qd| < {cfg.qd_settle:g} rad/s "
                      f"for {self.n_settled} frames")
            return self._converged(u_hat, clf, reason, **kw)
        if cfg.k_dwell > 0 and cfg.v_settle > 0.0:
            self.dwell.append((clf, float(np.max(np.abs(qd)))))
            if len(self.dwell) == cfg.k_dwell:
                v_mean, qd_mean = np.mean(self.dwell, axis=0)
                if v_mean < cfg.v_settle and qd_mean < cfg.qd_dwell:
                    reason = (f"dwelt: mean V {v_mean:.2g} < {cfg.v_settle:g} and mean max|qd| "
                              f"{qd_mean:.3f} < {cfg.qd_dwell:g} rad/s over {cfg.k_dwell} frames")
                    return self._converged(u_hat, clf, reason, **kw)
        self.qd_prev = qd
        return Command(qd=qd, clf=clf, status=Status.TRACKING, u_hat=u_hat, **kw)

    def guarded_step(self, body: Callable[[float, np.ndarray, float], Command], dt,
                     on_error: Callable[[], None] | None = None) -> Command:
        """The step contract around one policy step: ``body(dt_used, qd_sent, t0)`` computes the command
        (dt checked by ``control.step_period``; ``qd_sent`` the command returned last step; ``t0`` the
        ``perf_counter`` start); an exception becomes a ``stopped`` command (after ``on_error``), and
        ``finish`` bounds the result. Shared by ``Policy.step`` and ``OraclePolicy.step``."""
        t0 = time.perf_counter()
        qd_sent = self.qd_prev.copy()
        dt_used, replaced = step_period(dt, self.control)
        try:
            cmd = body(dt_used, qd_sent, t0)
        except Exception as e:  # a bug must not escape into a control loop
            if on_error is not None:
                on_error()
            cmd = self.stop(f"internal error: {type(e).__name__}: {e}")
        cmd = self.finish(cmd, qd_sent, dt_used, replaced)
        cmd.timings["total"] = time.perf_counter() - t0
        return cmd

    def finish(self, cmd: Command, qd_sent: np.ndarray, dt: float, dt_replaced: bool) -> Command:
        """Enforce the step contract on ``cmd`` (``control.enforce_limits`` against ``qd_sent``, the
        command returned last step): a moving command within the speed and acceleration limits, or a stop.
        ``dt`` s is the period the clamps used; ``dt_replaced`` whether the caller's dt was unusable."""
        cmd.dt = float(dt)
        if dt_replaced and not cmd.reason:
            cmd.reason = f"dt replaced by the nominal {self.control.dt:g} s (not a number in range)"
        if cmd.status in (Status.STOPPED, Status.CONVERGED):
            return cmd
        qd = enforce_limits(cmd.qd, qd_sent, self.control, dt)
        if qd is None:
            return self.stop(f"non-finite command {np.asarray(cmd.qd).tolist()}", timings=cmd.timings, dt=dt)
        self.qd_prev = qd
        cmd.qd = qd
        return cmd
