"""A captured view's board detections and its kind: the board on the flange (``FLANGE``, joint angles
given) or lying on the table (``TABLE``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.board import Detection

FLANGE, TABLE = "flange", "table"


@dataclass
class View:
    """One captured image's detections. ``kind`` is ``flange`` (board on the flange, ``q`` given) or
    ``table`` (board lying on the table, ``q`` ignored)."""

    name: str
    kind: str
    detection: Detection
    q: np.ndarray | None = None

    def __post_init__(self):
        if self.kind not in (FLANGE, TABLE):
            raise ValueError(f"view {self.name}: kind must be '{FLANGE}' or '{TABLE}', got {self.kind!r}")
        if self.kind == FLANGE:
            if self.q is None:
                raise ValueError(f"view {self.name}: a flange view needs joint angles q")
            self.q = np.asarray(self.q, float).reshape(6)
