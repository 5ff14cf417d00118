"""Cameras for the closed loop: a small protocol, an OpenCV capture (device or video file) and a
stale-frame check. ``read()`` returns ``(frame_bgr (H, W, 3) uint8 | None, timestamp_s)``; the timestamp
is ``time.monotonic()`` seconds at capture (the simulator's camera returns simulated time)."""

from __future__ import annotations

import time
from collections.abc import Callable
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
        self.t_start: float | None = None

    def update(self, frame: np.ndarray | None, t: float) -> bool:
        """Whether ``frame`` is a new frame: not None, with a finite timestamp later than the last one
        (a NaN, repeated or backwards timestamp is not a new frame, so a camera sending only those goes
        stale)."""
        try:
            t = float(t)
        except (TypeError, ValueError):
            return False
        if frame is None or not np.isfinite(t) or (self.last_t is not None and t <= self.last_t):
            return False
        self.last_t = t
        return True

    def start(self, now: float) -> None:
        """Begin waiting for the first frame at ``now``: without one, ``stale`` turns True only after
        ``max_age`` s (a camera's first frame arrives one latency after the loop starts)."""
        self.t_start = float(now)

    def stale(self, now: float) -> bool:
        if self.last_t is None and self.t_start is not None:
            return not (0.0 <= now - self.t_start <= self.max_age)
        return is_stale(self.last_t, now, self.max_age)


class OpenCVCamera:
    """``cv2.VideoCapture`` on a device index (``0`` or ``"0"``) or a video file path. A file plays at
    its own frame rate in real time (frames are dropped when the caller is slower, never queued), and
    returns None after its last frame.

    ``undistort`` (a ``lyrn_runtime.undistort.Undistorter``, or None for raw frames as a calibration
    capture needs them) is applied once to each new frame, so ``read`` returns the pinhole frames the
    network is trained on."""

    def __init__(
        self,
        device_or_file: int | str,
        width: int | None = None,
        height: int | None = None,
        clock=time.monotonic,
        undistort: Callable[[np.ndarray], np.ndarray] | None = None,
    ):
        import cv2

        self.clock = clock
        self.undistort = undistort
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
            return (self._undistorted(frame) if ok else None), now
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
                self._frame, self._frame_t = self._undistorted(frame), self._t0 + self._index / self.fps
        return self._frame, self._frame_t

    def _undistorted(self, frame: np.ndarray) -> np.ndarray:
        return frame if self.undistort is None else self.undistort(frame)

    def close(self) -> None:
        self.cap.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class FrozenFrameDetector:
    """A camera that keeps delivering the same pixels, whatever its timestamps say: ``update(frame, p)``
    returns True once ``frames`` consecutive new frames are identical (compared on a 1-in-``stride``
    pixel grid) while the tool moved more than ``motion`` m (``p`` (3,) m: the tcp position, inf-norm of
    its change since the image last changed). The arm is in view, so a moving tool changes the image; an
    arm at rest in a static scene may give identical frames, and it is not moving on stale information."""

    def __init__(self, frames: int = 10, motion: float = 0.02, stride: int = 4):
        if int(frames) != frames or frames < 1:
            raise ValueError(f"frames must be an integer >= 1, got {frames}")
        if not 0.0 < motion < 1.0 or int(stride) != stride or stride < 1:
            raise ValueError(f"need 0 < motion < 1 m and an integer stride >= 1, got {motion}, {stride}")
        self.frames, self.motion, self.stride = int(frames), float(motion), int(stride)
        self.reset()

    def reset(self) -> None:
        self._sample: np.ndarray | None = None  # strided pixels of the last changed frame
        self._p0: np.ndarray | None = None  # (3,) m tcp position when the image last changed
        self.repeats = 0  # consecutive identical frames

    def update(self, frame: np.ndarray, p: np.ndarray) -> bool:
        s = self.stride
        sample = np.ascontiguousarray(frame[::s, ::s])
        p = np.asarray(p, float)
        if self._sample is None or sample.shape != self._sample.shape or not np.array_equal(
            sample, self._sample
        ):
            self._sample, self._p0, self.repeats = sample, p.copy(), 0
            return False
        self.repeats += 1
        moved = float(np.max(np.abs(p - self._p0))) if p.shape == self._p0.shape else 0.0
        return self.repeats >= self.frames and moved > self.motion  # NaN p compares False
