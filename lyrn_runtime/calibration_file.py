"""The calibration file: camera intrinsics, distortion, image size, ``T_base_cam``, table height,
the workspace crop region, residual statistics and provenance. JSON with a schema version, written
atomically, type- and range-checked on load with the file, the field, the bound and the value named.

Camera frame convention: OpenCV (x right, y down, z forward along the optical axis).
``T_base_cam`` is the pose of that camera frame in the robot base frame.

The runtime reads this file (``lyrn run``, the simulator's camera); the estimation that writes it
(board, capture, solve) lives in the ``calibration`` package, which re-exports these names.
"""

from __future__ import annotations

import json
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lyrn_runtime.atomic import atomic_write_text
from lyrn_runtime.errors import LyrnError

SCHEMA_VERSION = 1
#: The simulated lab camera, shipped as package data.
DEFAULT_PATH = Path(__file__).with_name("default_sim_camera.json")


class CalibrationError(LyrnError, ValueError):
    """A calibration file is missing, corrupt or has an invalid field (named in the message)."""


@dataclass(frozen=True)
class CalibrationLimits:
    """The range of a plausible calibration; a value outside it is a corrupt or mistyped file."""

    focal_min: float = 0.1  # fx, fy lower bound, as a multiple of the image width
    focal_max: float = 20.0  # fx, fy upper bound, as a multiple of the image width
    max_image_side: int = 65536  # px
    max_dist_coeff: float = 1e3  # |k|, |p| of the OpenCV distortion model
    rotation_tol: float = 1e-6  # max |R^T R - I| and |det R - 1|
    bottom_row_tol: float = 1e-9  # max |last row - (0, 0, 0, 1)|
    max_translation: float = 5.0  # m, |t| of T_base_cam
    max_table_height: float = 3.0  # m, |table_height|


LIMITS = CalibrationLimits()


@dataclass
class Calibration:
    K: np.ndarray  # (3, 3) px
    dist: np.ndarray  # (5,) OpenCV k1 k2 p1 p2 k3
    image_size: tuple  # (width, height) px
    T_base_cam: np.ndarray  # (4, 4), OpenCV camera frame in the robot base frame, m
    table_height: float  # z of the table top in the base frame, m
    crop: tuple  # (x0, y0, w, h) px, the workspace region fed to the network
    residuals: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    def __post_init__(self):
        f = _typed_fields(self.__dict__, "calibration")
        self.K, self.dist, self.T_base_cam = f["K"], f["dist"], f["T_base_cam"]
        self.image_size, self.crop, self.table_height = f["image_size"], f["crop"], f["table_height"]
        validate(self)

    @property
    def T_cam_base(self) -> np.ndarray:
        return np.linalg.inv(self.T_base_cam)

    def project(self, X_base: np.ndarray, undistorted: bool = False) -> np.ndarray:
        """Base-frame points (N, 3) -> pixels (N, 2) of the raw camera image: ``cv2.projectPoints`` with
        ``K`` and ``dist``. ``undistorted``: pixels of the undistorted frame instead (the pinhole ``K``
        without distortion: ``lyrn_runtime.undistort.Undistorter``'s output and the simulator's frames)."""
        X = np.asarray(X_base, float).reshape(-1, 3)
        if not len(X):
            return np.zeros((0, 2))
        T = self.T_cam_base
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        dist = np.zeros(5) if undistorted else self.dist
        uv, _ = cv2.projectPoints(X, rvec, T[:3, 3], self.K, dist)
        return add_skew(uv.reshape(-1, 2), self.K)

    def to_dict(self) -> dict:
        return {
            "schema_version": SCHEMA_VERSION,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "image_size": list(self.image_size),
            "T_base_cam": self.T_base_cam.tolist(),
            "table_height": float(self.table_height),
            "crop": list(self.crop),
            "residuals": self.residuals,
            "provenance": self.provenance,
        }


def add_skew(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of OpenCV's projection, which reads only fx, fy, cx, cy of ``K``, with the skew
    ``K[0][1]`` applied (``u += s * y_d``, ``y_d = (v - cy) / fy``); unchanged when the skew is 0."""
    s = K[0, 1]
    if s:
        uv = uv.copy()
        uv[:, 0] += s * (uv[:, 1] - K[1, 2]) / K[1, 1]
    return uv


# --- checks ---------------------------------------------------------------------------------------
def _fail(where: str, name: str, bound: str, got, part: str = "") -> None:
    """Raise the ``CalibrationError`` of field ``name`` (``part``: the entry checked, e.g. fx)."""
    shown = repr(got.tolist() if isinstance(got, np.ndarray) else got)
    entry = f" {part}" if part else ""
    raise CalibrationError(f"{where}: field '{name}'{entry} must be {bound}, got {shown}")


def _is_real(x) -> bool:
    """A JSON or numpy number; booleans are not numbers here (``True`` would read as 1)."""
    return isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_))


def _real_array(value, shape_text: str, where: str, name: str) -> np.ndarray:
    """``value`` (nested lists or an array of numbers) as a float array; anything else fails."""
    if isinstance(value, np.ndarray):
        ok = value.dtype.kind in "iuf"
    else:

        def numeric(v) -> bool:
            return all(numeric(x) for x in v) if isinstance(v, (list, tuple)) else _is_real(v)

        ok = isinstance(value, (list, tuple)) and numeric(value)
    if not ok:
        _fail(where, name, f"a {shape_text} of numbers", value)
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        _fail(where, name, f"a {shape_text} of finite numbers", value)


def _int_tuple(value, n: int, what: str, where: str, name: str) -> tuple:
    if (
        not isinstance(value, (list, tuple, np.ndarray))
        or len(value) != n
        or not all(isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)) for v in value)
    ):
        _fail(where, name, f"{n} integers {what}", value)
    return tuple(int(v) for v in value)


def _typed_fields(d: dict, where: str) -> dict:
    """The six checked fields of ``d`` converted to their types (arrays, int tuples, float)."""
    h = d["table_height"]
    if not _is_real(h):
        _fail(where, "table_height", "a number (m)", h)
    return {
        "K": _real_array(d["K"], "3x3 matrix", where, "K"),
        "dist": _real_array(d["dist"], "list", where, "dist").reshape(-1),
        "T_base_cam": _real_array(d["T_base_cam"], "4x4 matrix", where, "T_base_cam"),
        "image_size": _int_tuple(d["image_size"], 2, "(width, height) px", where, "image_size"),
        "crop": _int_tuple(d["crop"], 4, "(x0, y0, w, h) px", where, "crop"),
        "table_height": float(h),
    }


def _check_image_size(size: tuple, where: str, lim: CalibrationLimits) -> None:
    if not all(1 <= v <= lim.max_image_side for v in size):
        _fail(where, "image_size", f"(width, height) within [1, {lim.max_image_side}] px", size)


def _check_K(K: np.ndarray, size: tuple, where: str, lim: CalibrationLimits) -> None:
    W, H = size
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        _fail(where, "K", "a finite 3x3 matrix", K)
    if np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-9 or K[1, 0] != 0:
        _fail(where, "K", "[[fx, s, cx], [0, fy, cy], [0, 0, 1]]", K)
    lo, hi = lim.focal_min * W, lim.focal_max * W
    for part, f in (("fx (K[0][0])", K[0, 0]), ("fy (K[1][1])", K[1, 1])):
        if not lo <= f <= hi:
            width = f"{lim.focal_min:g}x to {lim.focal_max:g}x the image width {W}"
            bound = f"within [{lo:g}, {hi:g}] px ({width})"
            _fail(where, "K", bound, float(f), part)
    if not (0 <= K[0, 2] <= W and 0 <= K[1, 2] <= H):
        _fail(where, "K", f"inside the {W}x{H} image", (float(K[0, 2]), float(K[1, 2])),
              "principal point (cx, cy)")


def _check_dist(dist: np.ndarray, where: str, lim: CalibrationLimits) -> None:
    if dist.shape not in ((4,), (5,), (8,)):
        _fail(where, "dist", "4, 5 or 8 coefficients (OpenCV k1 k2 p1 p2 [k3 [k4 k5 k6]])", dist)
    if not np.all(np.isfinite(dist)) or np.abs(dist).max() > lim.max_dist_coeff:
        _fail(where, "dist", f"finite coefficients within +-{lim.max_dist_coeff:g}", dist)


def _check_table_height(h: float, where: str, lim: CalibrationLimits) -> None:
    if not (np.isfinite(h) and abs(h) <= lim.max_table_height):
        _fail(where, "table_height", f"a finite height within {lim.max_table_height:g} m of the base (m)", h)


def _check_T_base_cam(T: np.ndarray, table_height: float, where: str, lim: CalibrationLimits) -> None:
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        _fail(where, "T_base_cam", "a finite 4x4 matrix", T)
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > lim.bottom_row_tol:
        _fail(where, "T_base_cam", "a rigid transform with last row 0 0 0 1", T[3])
    R = T[:3, :3]
    ortho = float(np.abs(R.T @ R - np.eye(3)).max())
    if ortho > lim.rotation_tol:
        _fail(where, "T_base_cam", f"orthonormal (|R^T R - I| <= {lim.rotation_tol:g})", ortho, "rotation")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > lim.rotation_tol:
        _fail(where, "T_base_cam", f"+1 within {lim.rotation_tol:g} (a rotation, not a reflection)", det,
              "det R")
    t = T[:3, 3]
    if np.linalg.norm(t) >= lim.max_translation:
        _fail(where, "T_base_cam", f"within |t| < {lim.max_translation:g} m of the base", t, "translation t")
    if t[2] <= table_height:
        _fail(where, "T_base_cam", f"above the table (z > table_height = {table_height:g} m)", float(t[2]),
              "camera z")


def _check_crop(crop: tuple, size: tuple, where: str) -> None:
    x0, y0, w, h = crop
    W, H = size
    if w <= 0 or h <= 0 or x0 < 0 or y0 < 0 or x0 + w > W or y0 + h > H:
        _fail(where, "crop", f"(x0, y0, w, h) with w, h > 0 inside the {W}x{H} image", crop)


def _check_fields(f: dict, where: str, lim: CalibrationLimits = LIMITS) -> None:
    _check_image_size(f["image_size"], where, lim)
    _check_K(f["K"], f["image_size"], where, lim)
    _check_dist(f["dist"], where, lim)
    _check_table_height(f["table_height"], where, lim)
    _check_T_base_cam(f["T_base_cam"], f["table_height"], where, lim)
    _check_crop(f["crop"], f["image_size"], where)
    for name in ("residuals", "provenance"):
        if not isinstance(f[name], dict):
            _fail(where, name, "a JSON object", f[name])


def validate(c: Calibration, where: str = "calibration") -> None:
    """Raise ``CalibrationError`` naming ``where``, the field, the bound and the value when a field of
    ``c`` is outside ``LIMITS``."""
    _check_fields(c.__dict__, where)


_REQUIRED = ("schema_version", "K", "dist", "image_size", "T_base_cam", "table_height", "crop")


def from_dict(d: dict, where: str = "calibration") -> Calibration:
    """The ``Calibration`` of a parsed JSON object, every field type- and range-checked; errors name
    ``where`` (the file in ``load``)."""
    if not isinstance(d, dict):
        raise CalibrationError(f"{where}: must hold a JSON object, got {type(d).__name__}")
    for k in _REQUIRED:
        if k not in d:
            raise CalibrationError(f"{where}: field '{k}' is missing")
    v = d["schema_version"]
    if isinstance(v, bool) or v != SCHEMA_VERSION:
        _fail(where, "schema_version", f"{SCHEMA_VERSION}", v)
    f = _typed_fields(d, where)
    f.update(residuals=d.get("residuals", {}), provenance=d.get("provenance", {}))
    _check_fields(f, where)
    return Calibration(**f)


def load(path: str | os.PathLike | None = None) -> Calibration:
    """Load and validate a calibration file (the shipped simulated lab camera when ``path`` is None)."""
    path = Path(path) if path is not None else DEFAULT_PATH
    where = f"calibration file {path}"
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CalibrationError(f"cannot read calibration file {path}: {e}") from e
    try:
        d = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise CalibrationError(f"{where} is not valid JSON (corrupt or truncated): {e}") from e
    return from_dict(d, where)


def save(calib: Calibration, path: str | os.PathLike) -> None:
    """Validate and write ``calib`` atomically as JSON."""
    validate(calib)
    atomic_write_text(path, json.dumps(calib.to_dict(), indent=2) + "\n")
