"""The one preprocessing function shared by data generation, training and the runtime.

Pipeline: full camera frame (BGR, any render scale) -> crop the workspace region -> resize to the
network input (``cv2.INTER_AREA``) -> RGB uint8 ``(S_in, S_in, 3)``. ``to_network_input`` then makes
the float tensor the ONNX graph takes (``(B, 3, S_in, S_in)`` RGB in [0, 1]); ImageNet mean/std
normalisation is baked into the graph.

A crop that is an integer multiple of the input size in both directions (the 768 px crop of the 1280 x 768
camera: 6 x 128) is shrunk by ``lyrn_runtime._area`` when that optional C module is built: the same
bytes as ``cv2.resize(INTER_AREA)`` + ``cv2.cvtColor(BGR2RGB)`` (tested against both; the rounding for
every factor pair up to 8 x 8), because OpenCV's own loop for factors other than 2 x 2 is its generic
per-pixel one.
``AREA_BACKEND`` says which is in use; any other crop goes through OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

try:  # the optional integer-factor area resize (lyrn_runtime/_area.c)
    from lyrn_runtime import _area as _area_c
except ImportError:  # not built (no C compiler at install time): OpenCV for every crop
    _area_c = None

#: ``"c"`` when integer-factor crops are shrunk by ``lyrn_runtime._area``, else ``"opencv"``.
AREA_BACKEND = "c" if _area_c is not None else "opencv"

#: ``lyrn.resize`` values the runtime implements: ``INTER_AREA`` when shrinking (``INTER_LINEAR`` when a
#: frame is smaller than the network input), as ``preprocess`` does.
RESIZE_METHODS = ("INTER_AREA",)


@dataclass(frozen=True)
class CropResize:
    """Crop ``(x0, y0, w, h)`` in pixels of a frame of ``full_size = (width, height)``, resized to
    ``input_size`` x ``input_size``. A frame rendered at another scale is cropped at the same
    relative place."""

    crop: tuple  # (x0, y0, w, h) px in the full-resolution frame
    full_size: tuple  # (width, height) px of the full-resolution frame
    input_size: int

    def __post_init__(self):
        x0, y0, w, h = self.crop
        W, H = self.full_size
        if w <= 0 or h <= 0 or x0 < 0 or y0 < 0 or x0 + w > W or y0 + h > H:
            raise ValueError(f"crop {self.crop} does not lie inside a frame of size {self.full_size}")
        if self.input_size < 8:
            raise ValueError(f"input_size must be >= 8, got {self.input_size}")

    def crop_at_scale(self, width: int, height: int) -> tuple[int, int, int, int]:
        """The crop in pixels of a frame of ``(width, height)`` (same aspect as ``full_size``)."""
        W, H = self.full_size
        sx, sy = width / W, height / H
        if abs(sx - sy) > 0.02 * max(sx, sy):
            raise ValueError(f"frame {width}x{height} does not have the aspect ratio of {W}x{H}")
        x0, y0, w, h = self.crop
        return (int(round(x0 * sx)), int(round(y0 * sy)), int(round(w * sx)), int(round(h * sy)))

    def full_to_input(self, uv: np.ndarray) -> np.ndarray:
        """Map full-resolution pixel coordinates (..., 2) to network-input pixel coordinates."""
        x0, y0, w, h = self.crop
        uv = np.asarray(uv, float)
        return np.stack(
            [(uv[..., 0] - x0) * self.input_size / w, (uv[..., 1] - y0) * self.input_size / h], -1
        )


def check_frame(image_bgr: np.ndarray) -> str | None:
    """None when ``image_bgr`` is a usable (H, W, 3) uint8 frame, else the reason it is not."""
    if not isinstance(image_bgr, np.ndarray):
        return f"image must be a numpy array, got {type(image_bgr).__name__}"
    if image_bgr.dtype != np.uint8:
        return f"image dtype must be uint8, got {image_bgr.dtype}"
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        return f"image must have shape (H, W, 3), got {image_bgr.shape}"
    if image_bgr.shape[0] < 8 or image_bgr.shape[1] < 8:
        return f"image too small: {image_bgr.shape}"
    return None


@lru_cache(maxsize=16)
def area_lut(kx: int, ky: int) -> bytes:
    """OpenCV's INTER_AREA rounding of a ``kx`` x ``ky`` block's sum (0 .. 255 kx ky) to its uint8 mean:
    half up in integers for 2 x 2 (its vector path), else the float32 product with 1 / (kx ky) rounded
    to nearest even (its generic path)."""
    n = kx * ky
    s = np.arange(255 * n + 1)
    if (kx, ky) == (2, 2):
        mean = (s + 2) // 4
    else:
        mean = np.rint(s.astype(np.float32) * np.float32(1.0 / n))
    return np.clip(mean, 0, 255).astype(np.uint8).tobytes()


def _area_factors(w: int, h: int, size: int) -> tuple[int, int] | None:
    """``(kx, ky)`` when a ``w`` x ``h`` crop shrinks to ``size`` by integer factors the C loop takes."""
    if _area_c is None or w % size or h % size:
        return None
    kx, ky = w // size, h // size
    return (kx, ky) if 1 <= kx <= 16 and 1 <= ky <= 16 else None


def preprocess(image_bgr: np.ndarray, cr: CropResize) -> np.ndarray:
    """Full frame (H, W, 3) uint8 BGR -> network image (S_in, S_in, 3) uint8 RGB."""
    reason = check_frame(image_bgr)
    if reason:
        raise ValueError(reason)
    H, W = image_bgr.shape[:2]
    x0, y0, w, h = cr.crop_at_scale(W, H)
    k = _area_factors(w, h, cr.input_size)
    if k is not None and image_bgr.flags.c_contiguous and x0 + w <= W and y0 + h <= H:
        out = np.empty((cr.input_size, cr.input_size, 3), np.uint8)
        _area_c.area_rgb(image_bgr, out, H, W, cr.input_size, x0, y0, k[0], k[1], area_lut(*k))
        return out
    return shrink_opencv(image_bgr, (x0, y0, w, h), cr.input_size)


def shrink_opencv(image_bgr: np.ndarray, crop: tuple, size: int) -> np.ndarray:
    """The crop ``(x0, y0, w, h)`` px of a frame (H, W, 3) uint8 BGR -> (size, size, 3) uint8 RGB by OpenCV:
    ``INTER_AREA`` when shrinking, ``INTER_LINEAR`` when the crop is narrower than ``size``. What
    ``preprocess`` does where the C loop does not apply."""
    x0, y0, w, h = crop
    interp = cv2.INTER_AREA if w >= size else cv2.INTER_LINEAR
    out = cv2.resize(image_bgr[y0 : y0 + h, x0 : x0 + w], (size, size), interpolation=interp)
    return cv2.cvtColor(out, cv2.COLOR_BGR2RGB)


def to_network_input(images_rgb: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(S, S, 3) or (B, S, S, 3) uint8 RGB -> (B, 3, S, S) float32 in [0, 1], written into ``out`` (a
    (B, 3, S, S) float32 array, the same values) when given."""
    x = np.asarray(images_rgb)
    if x.ndim == 3:
        x = x[None]
    if out is None:
        return np.ascontiguousarray(x.transpose(0, 3, 1, 2), dtype=np.float32) * np.float32(1.0 / 255.0)
    return np.multiply(x.transpose(0, 3, 1, 2), np.float32(1.0 / 255.0), out=out)
