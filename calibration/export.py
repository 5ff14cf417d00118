"""The calibration file in the formats other tools read: OpenCV FileStorage YAML and ROS ``camera_info``.

``opencv``: ``cv2.FileStorage`` YAML with ``image_width``, ``image_height``, ``camera_matrix`` (3x3),
``distortion_coefficients`` (Nx1, OpenCV order k1 k2 p1 p2 [k3 [k4 k5 k6]]), ``T_base_cam`` (4x4, m),
``table_height`` (m) and ``crop`` (1x4 px: x0 y0 w h) -- the names of OpenCV's calibration sample.

``camera-info``: the YAML of ``camera_calibration_parsers`` (``camera_info_manager`` loads it with a
``file://`` URL): ``distortion_model`` ``plumb_bob`` (5 coefficients; 4 are padded with k3 = 0), or
``rational_polynomial`` when k4..k6 are non-zero. The rectification is the identity and the projection
matrix is ``[K | 0]``: the undistorted image is the pinhole camera ``K`` (``lyrn_runtime.undistort``).
``camera_info`` has no extrinsics; ``T_base_cam`` is written as a comment with the static transform to
publish (the camera frame is the optical frame: x right, y down, z forward).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import cv2
import numpy as np

from lyrn_runtime.atomic import atomic_write_text
from lyrn_runtime.calibration_file import Calibration
from lyrn_runtime.se3 import matrix_to_rotvec

FORMATS = ("opencv", "camera-info")


@dataclass(frozen=True)
class CameraInfoConfig:
    camera_name: str = "camera"  # the name the camera driver publishes (camera_info_manager checks it)

    def __post_init__(self):
        if not re.fullmatch(r"[A-Za-z0-9_]+", self.camera_name):
            raise ValueError(
                f"camera_name must be letters, digits and '_' (a ROS camera name), got {self.camera_name!r}"
            )


def opencv_yaml(calib: Calibration) -> str:
    """The calibration as OpenCV FileStorage YAML text."""
    fs = cv2.FileStorage(".yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.writeComment("lyrn camera calibration; T_base_cam: pose of the OpenCV camera frame in the robot base")
    fs.write("image_width", int(calib.image_size[0]))
    fs.write("image_height", int(calib.image_size[1]))
    fs.write("camera_matrix", np.asarray(calib.K, np.float64))
    fs.write("distortion_coefficients", np.asarray(calib.dist, np.float64).reshape(-1, 1))
    fs.write("T_base_cam", np.asarray(calib.T_base_cam, np.float64))
    fs.write("table_height", float(calib.table_height))
    fs.write("crop", np.asarray(calib.crop, np.int32).reshape(1, 4))
    return fs.releaseAndGetString()


def ros_distortion(dist: np.ndarray) -> tuple[str, list[float]]:
    """``(distortion_model, D)`` of ROS for OpenCV coefficients: plumb_bob (k1 k2 p1 p2 k3) unless
    k4..k6 are non-zero (rational_polynomial, 8 coefficients)."""
    d = np.zeros(8)
    d[: len(dist)] = dist
    if np.any(d[5:]):
        return "rational_polynomial", d.tolist()
    return "plumb_bob", d[:5].tolist()


def _quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    r = matrix_to_rotvec(R)
    th = float(np.linalg.norm(r))
    axis = r / th if th > 0 else np.zeros(3)
    return np.array([*(np.sin(th / 2) * axis), np.cos(th / 2)])


def _matrix(name: str, rows: int, cols: int, data) -> list[str]:
    values = ", ".join(repr(float(v)) for v in np.asarray(data, float).reshape(-1))
    return [f"{name}:", f"  rows: {rows}", f"  cols: {cols}", f"  data: [{values}]"]


def camera_info_yaml(calib: Calibration, config: CameraInfoConfig = CameraInfoConfig()) -> str:
    """The calibration as a ROS ``camera_info`` YAML file (``camera_calibration_parsers`` layout)."""
    model, D = ros_distortion(calib.dist)
    K = np.asarray(calib.K, float)
    P = np.hstack([K, np.zeros((3, 1))])
    t, q = calib.T_base_cam[:3, 3], _quaternion_xyzw(calib.T_base_cam[:3, :3])
    names = ("x", "y", "z", "qx", "qy", "qz", "qw")
    tf = " ".join(f"--{k} {float(v)!r}" for k, v in zip(names, [*t, *q], strict=True))
    lines = [
        "# lyrn camera calibration (ROS camera_info). T_base_cam, the camera's optical frame in the robot",
        "# base frame (the controller's base, not base_link), as a static transform:",
        f"# ros2 run tf2_ros static_transform_publisher {tf} --frame-id base --child-frame-id "
        f"{config.camera_name}_optical_frame",
        f"image_width: {int(calib.image_size[0])}",
        f"image_height: {int(calib.image_size[1])}",
        f"camera_name: {config.camera_name}",
        *_matrix("camera_matrix", 3, 3, K),
        f"distortion_model: {model}",
        *_matrix("distortion_coefficients", 1, len(D), D),
        *_matrix("rectification_matrix", 3, 3, np.eye(3)),
        *_matrix("projection_matrix", 3, 4, P),
    ]
    return "\n".join(lines) + "\n"


def export(calib: Calibration, fmt: str, path: str | os.PathLike,
           config: CameraInfoConfig = CameraInfoConfig()) -> None:
    """Write ``calib`` to ``path`` atomically in ``fmt`` (one of ``FORMATS``)."""
    if fmt == "opencv":
        text = opencv_yaml(calib)
    elif fmt == "camera-info":
        text = camera_info_yaml(calib, config)
    else:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    atomic_write_text(path, text)
