"""The calibration file: camera intrinsics, distortion, image size, ``T_base_cam``, table height,
the workspace crop region, residual statistics and provenance. JSON with a schema version, written
atomically, validated on load with the bad field named.

Camera frame convention: OpenCV (x right, y down, z forward along the optical axis).
``T_base_cam`` is the pose of that camera frame in the robot base frame.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lyrn_runtime.errors import LyrnError

SCHEMA_VERSION = 1
DEFAULT_PATH = Path(__file__).with_name("default_sim_camera.json")


class CalibrationError(LyrnError, ValueError):
    """A calibration file is missing, corrupt or has an invalid field (named in the message)."""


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
        self.K = np.asarray(self.K, float)
        self.dist = np.asarray(self.dist, float).reshape(-1)
        self.T_base_cam = np.asarray(self.T_base_cam, float)
        self.image_size = tuple(int(v) for v in self.image_size)
        self.crop = tuple(int(v) for v in self.crop)
        validate(self)

    @property
    def T_cam_base(self) -> np.ndarray:
        return np.linalg.inv(self.T_base_cam)

    def project(self, X_base: np.ndarray) -> np.ndarray:
        """Pinhole projection (no distortion) of base-frame points (N, 3) -> pixels (N, 2)."""
        X = np.asarray(X_base, float).reshape(-1, 3)
        Xc = X @ self.T_cam_base[:3, :3].T + self.T_cam_base[:3, 3]
        uvw = Xc @ self.K.T
        return uvw[:, :2] / uvw[:, 2:3]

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


def _fail(name: str, why: str):
    raise CalibrationError(f"calibration field '{name}': {why}")


def validate(c: Calibration) -> None:
    if c.K.shape != (3, 3) or not np.all(np.isfinite(c.K)):
        _fail("K", f"must be a finite 3x3 matrix, got shape {c.K.shape}")
    if c.K[0, 0] <= 0 or c.K[1, 1] <= 0 or abs(c.K[2, 2] - 1) > 1e-9 or np.any(c.K[2, :2] != 0):
        _fail("K", "must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    if c.dist.shape not in ((4,), (5,), (8,)) or not np.all(np.isfinite(c.dist)):
        _fail("dist", f"must hold 4, 5 or 8 finite coefficients, got {c.dist.shape}")
    if len(c.image_size) != 2 or min(c.image_size) <= 0:
        _fail("image_size", f"must be (width, height) > 0, got {c.image_size}")
    T = c.T_base_cam
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        _fail("T_base_cam", f"must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    bottom_ok = np.abs(T[3] - [0, 0, 0, 1]).max() <= 1e-9
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0 or not bottom_ok:
        _fail("T_base_cam", "is not a rigid transform (rotation not orthonormal or bottom row not 0 0 0 1)")
    if not np.isfinite(c.table_height) or abs(c.table_height) > 3.0:
        _fail("table_height", f"must be a finite height within 3 m of the base, got {c.table_height}")
    x0, y0, w, h = c.crop if len(c.crop) == 4 else (0, 0, 0, 0)
    W, H = c.image_size
    if len(c.crop) != 4 or w <= 0 or h <= 0 or x0 < 0 or y0 < 0 or x0 + w > W or y0 + h > H:
        _fail("crop", f"must be (x0, y0, w, h) inside the {W}x{H} image, got {c.crop}")


_REQUIRED = ("schema_version", "K", "dist", "image_size", "T_base_cam", "table_height", "crop")


def from_dict(d: dict) -> Calibration:
    if not isinstance(d, dict):
        raise CalibrationError("calibration file must hold a JSON object")
    for k in _REQUIRED:
        if k not in d:
            _fail(k, "is missing")
    if d["schema_version"] != SCHEMA_VERSION:
        _fail("schema_version", f"expected {SCHEMA_VERSION}, got {d['schema_version']!r}")
    try:
        arrays = {k: np.asarray(d[k], dtype=float) for k in ("K", "dist", "T_base_cam")}
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"calibration field holds a non-numeric value: {e}") from e
    for k in ("image_size", "crop"):
        if not isinstance(d[k], list) or not all(isinstance(v, (int, float)) for v in d[k]):
            _fail(k, f"must be a list of numbers, got {d[k]!r}")
    if not isinstance(d["table_height"], (int, float)):
        _fail("table_height", f"must be a number, got {d['table_height']!r}")
    return Calibration(
        K=arrays["K"],
        dist=arrays["dist"],
        image_size=tuple(d["image_size"]),
        T_base_cam=arrays["T_base_cam"],
        table_height=float(d["table_height"]),
        crop=tuple(d["crop"]),
        residuals=d.get("residuals", {}),
        provenance=d.get("provenance", {}),
    )


def load(path: str | os.PathLike | None = None) -> Calibration:
    """Load and validate a calibration file (the shipped simulated lab camera when ``path`` is None)."""
    path = Path(path) if path is not None else DEFAULT_PATH
    try:
        text = path.read_text()
    except OSError as e:
        raise CalibrationError(f"cannot read calibration file {path}: {e}") from e
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise CalibrationError(f"calibration file {path} is not valid JSON: {e}") from e
    return from_dict(d)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename; mode 0644)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def save(calib: Calibration, path: str | os.PathLike) -> None:
    """Validate and write ``calib`` atomically as JSON."""
    validate(calib)
    atomic_write_text(path, json.dumps(calib.to_dict(), indent=2) + "\n")
