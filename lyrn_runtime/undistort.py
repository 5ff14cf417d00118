"""Lens undistortion of real camera frames: a remap built once from the calibrated ``K`` and ``dist``.

The undistorted frame is the ideal pinhole camera with the *same* ``K`` (``initUndistortRectifyMap`` with
``newCameraMatrix = K``, no rectification): a base-frame point lands at ``Calibration.project(X,
undistorted=True)``, as in the simulator's frames the network is trained on, so the calibrated crop
stays the network's crop. A new matrix (``getOptimalNewCameraMatrix``) would rescale and shift the
image and the crop with it. Pixels whose source falls outside the raw frame (the corners under strong
barrel distortion) are black.

Simulator frames are rendered without distortion: with all coefficients zero the undistorter is the
identity and returns the frame itself (no remap, no copy).

    undistort = Undistorter.from_calibration(calib)   # maps built here, at calib.image_size
    frame = undistort(raw_bgr)                        # (H, W, 3) uint8, same size
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lyrn_runtime.errors import LyrnError


class FrameSizeError(LyrnError, ValueError):
    """A camera frame does not have the calibrated aspect ratio (a different camera or sensor mode)."""


@dataclass(frozen=True)
class UndistortConfig:
    """How the remap samples the raw frame."""

    # bilinear: sub-pixel shifts without the ringing of INTER_CUBIC, at about half its cost
    interpolation: int = cv2.INTER_LINEAR
    # CV_16SC2 maps (1/32 px steps): a 1280x768 remap in 3.7 ms against 6.3 ms with float maps (2 cores)
    fixed_point: bool = True
    border_value: int = 0  # grey level where the source lies outside the raw frame


def scale_K(K: np.ndarray, image_size: tuple, size: tuple) -> np.ndarray:
    """``K`` of the same camera imaged at ``size`` (W', H') instead of ``image_size`` (pixel centres kept).
    The distortion coefficients act on normalised coordinates and do not change with the size."""
    sx, sy = size[0] / image_size[0], size[1] / image_size[1]
    Ks = np.array(K, float)
    Ks[0, :2] *= sx
    Ks[1, :2] *= sy
    Ks[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    Ks[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return Ks


class Undistorter:
    """``undistort(frame) -> frame``: the remap of a raw (H, W, 3) uint8 frame into the pinhole camera
    ``K``. The maps for ``image_size`` are built on construction; a frame of another size with the same
    aspect (a camera opened at another resolution) gets its own maps, built once on its first frame."""

    def __init__(self, K: np.ndarray, dist: np.ndarray, image_size: tuple,
                 config: UndistortConfig = UndistortConfig()):
        self.K = np.array(K, float)
        self.dist = np.asarray(dist, float).reshape(-1)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.config = config
        self.identity = not np.any(self.dist)
        self._maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        if not self.identity:
            self.maps(self.image_size)

    @classmethod
    def from_calibration(cls, calib, config: UndistortConfig = UndistortConfig()) -> Undistorter:
        """The undistorter of a ``Calibration`` (its ``K``, ``dist`` and ``image_size``)."""
        return cls(calib.K, calib.dist, calib.image_size, config)

    def maps(self, size: tuple) -> tuple[np.ndarray, np.ndarray]:
        """The ``cv2.remap`` maps for frames of ``size`` (W, H), built on the first call for that size."""
        size = (int(size[0]), int(size[1]))
        if size not in self._maps:
            W, H = self.image_size
            sx, sy = size[0] / W, size[1] / H
            if abs(sx - sy) > 0.02 * max(sx, sy):
                raise FrameSizeError(
                    f"camera frame {size[0]}x{size[1]} does not have the aspect of the calibrated "
                    f"{W}x{H}: open the camera at the calibrated size or recalibrate"
                )
            K = scale_K(self.K, self.image_size, size)
            mx, my = cv2.initUndistortRectifyMap(K, self.dist, None, K, size, cv2.CV_32FC1)
            if K[0, 1]:  # OpenCV's distorted side reads only fx, fy, cx, cy: add the skew (as ``project``)
                mx += np.float32(K[0, 1] / K[1, 1]) * (my - np.float32(K[1, 2]))
            if self.config.fixed_point:
                mx, my = cv2.convertMaps(mx, my, cv2.CV_16SC2)
            self._maps[size] = (mx, my)
        return self._maps[size]

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        if self.identity:
            return frame
        m1, m2 = self.maps((frame.shape[1], frame.shape[0]))
        c = self.config
        return cv2.remap(frame, m1, m2, c.interpolation, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(c.border_value,) * 3)
