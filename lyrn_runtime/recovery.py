"""Per-frame state of the blocked-motion recovery: is the arm following its commands and making progress?

``MotionWindow.update(q, dq_commanded, V)`` takes, each tracking frame, the measured joints q (6,) rad, the
joint displacement commanded since the previous frame (``qd_sent * dt``, (6,) rad) and the followed
cluster's predicted V, and says whether the recovery should start:

- **blocked** (``control.blocked`` over the last ``stall_frames`` frames): the commanded displacement
  reached ``stall_commanded`` rad and the arm covered less than ``stall_follow`` of it (an arm pressed
  against a moved mug's wall);
- **no progress** (``control.no_progress`` over the last ``progress_frames`` frames): a smaller commanded
  displacement (``progress_commanded`` rad) that the arm does not follow either, while V_hat has not fallen
  by ``progress_drop`` of its value and is above ``v_settle``: a finger resting on a mug's rim, where the
  command is only ~0.045 rad/s and V_hat stays near 0.0056 until the timeout.

A slow final approach (the arm follows its small commands) or a dither (commands that cancel out) fires
neither. The windows keep running sums, so an update costs O(1).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from lyrn_runtime.control import ControlConfig, blocked, no_progress


class _Window:
    """The last ``n`` (6,) vectors and their running sum."""

    def __init__(self, n: int):
        self.items: deque = deque(maxlen=max(1, n))
        self.total = np.zeros(6)

    def push(self, v: np.ndarray) -> None:
        if len(self.items) == self.items.maxlen:
            self.total = self.total - self.items[0]
        self.items.append(v)
        self.total = self.total + v

    @property
    def full(self) -> bool:
        return len(self.items) == self.items.maxlen


class MotionWindow:
    """Following-error and progress windows over the frames since the last reset (see the module doc)."""

    def __init__(self, cfg: ControlConfig):
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        c = self.cfg
        n = max(c.stall_frames, c.progress_frames)
        self.q: deque = deque(maxlen=n + 1)  # (6,) rad, the last n + 1 measured q
        self.fast = _Window(c.stall_frames)  # commanded displacements (6,) rad
        self.slow = _Window(c.progress_frames)
        self.V: deque = deque(maxlen=max(1, c.progress_frames))  # followed cluster's V_hat

    def update(self, q: np.ndarray, dq_commanded: np.ndarray | None, V: float | None) -> str | None:
        """Record one tracking frame; ``"blocked"`` or ``"no progress"`` when the recovery should start
        (the windows are then cleared), else None. ``dq_commanded`` is None on the first frame."""
        c = self.cfg
        if dq_commanded is not None and self.q:
            self.fast.push(dq_commanded)
            self.slow.push(dq_commanded)
            self.V.append(np.nan if V is None else float(V))
        self.q.append(np.asarray(q, float).copy())
        why = None
        if c.stall_frames > 0 and self.fast.full and len(self.q) > c.stall_frames:
            if blocked(self.q[-1] - self.q[-1 - c.stall_frames], self.fast.total, c):
                why = "blocked"
        if why is None and c.progress_frames > 0 and self.slow.full and len(self.q) > c.progress_frames:
            if no_progress(self.q[-1] - self.q[-1 - c.progress_frames], self.slow.total,
                           np.asarray(self.V, float), c):
                why = "no progress"
        if why is not None:
            self.reset()
        return why
