"""Cameras for the closed loop: a small protocol, an OpenCV capture (device or video file) and a
stale-frame check. ``read()`` returns ``(frame_bgr (H, W, 3) uint8 | None, timestamp_s)``; the timestamp
is ``time.monotonic()`` seconds at capture (the simulator's camera returns simulated time)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from lyrn_runtime.errors import LyrnError


class CameraError(LyrnError, RuntimeError):
    """A camera cannot be opened (the device or file is named in the message)."""


@runtime_checkable
class Camera(Protocol):
    def read(self) -> tuple[np.ndarray | None, float]:
        """The newest frame (H, W, 3) uint8 BGR or None when there is none, and its timestamp in s."""
        ...


def is_stale(frame_t: float | None, now: float, max_age: float) -> bool:
    """True when there is no frame (``frame_t`` None), it is older than ``max_age`` s at ``now``, or it is
    stamped more than ``max_age`` in the future (a camera clock that disagrees with ours is not trusted)."""
    if max_age <= 0:
        raise ValueError(f"max_age must be > 0 s, got {max_age}")
    return frame_t is None or abs(now - frame_t) > max_age


class StaleFrameDetector:
    """Tracks frames by timestamp: ``update(frame, t, now)`` returns whether the frame is new, and
    ``stale(now)`` whether the newest frame is older than ``max_age`` s (or none has arrived)."""

    def __init__(self, max_age: float = 0.1):
        if max_age <= 0:
            raise ValueError(f"max_age must be > 0 s, got {max_age}")
        self.max_age = float(max_age)
        self.last_t: float | None = None

    def update(self, frame: np.ndarray | None, t: float) -> bool:
        if frame is None or (self.last_t is not None and t <= self.last_t):
            return False
        self.last_t = float(t)
        return True

    def stale(self, now: float) -> bool:
        return is_stale(self.last_t, now, self.max_age)


class OpenCVCamera:
    """``cv2.VideoCapture`` on a device index (``0`` or ``"0"``) or a video file path. A file plays at
    its own frame rate in real time (frames are dropped when the caller is slower, never queued), and
    returns None after its last frame."""

    def __init__(
        self,
        device_or_file: int | str,
        width: int | None = None,
        height: int | None = None,
        clock=time.monotonic,
    ):
        import cv2

        self.clock = clock
        src = device_or_file
        if isinstance(src, str) and src.strip().isdigit():
            src = int(src)
        self.is_file = not isinstance(src, int)
        if self.is_file and not Path(src).is_file():
            raise CameraError(f"video file {src} does not exist")
        self.cap = cv2.VideoCapture(src if isinstance(src, int) else str(src))
        if not self.cap.isOpened():
            raise CameraError(
                f"cannot open camera {device_or_file!r} with OpenCV "
                "(no such device, or a codec OpenCV cannot decode)"
            )
        if width and height and not self.is_file:
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        fps = self.cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and fps > 0 else 30.0
        self._t0 = self.clock()
        self._index = -1  # file frames already decoded
        self._frame: np.ndarray | None = None
        self._frame_t = 0.0

    def read(self) -> tuple[np.ndarray | None, float]:
        now = self.clock()
        if not self.is_file:
            ok, frame = self.cap.read()
            return (frame if ok else None), now
        want = int((now - self._t0) * self.fps)  # the frame a real-time playback shows now
        while self._index < want:
            ok = self.cap.grab()
            if not ok:
                return None, now
            self._index += 1
            if self._index == want:
                ok, frame = self.cap.retrieve()
                if not ok:
                    return None, now
                self._frame, self._frame_t = frame, self._t0 + self._index / self.fps
        return self._frame, self._frame_t

    def close(self) -> None:
        self.cap.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
