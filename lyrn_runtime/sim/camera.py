"""The calibrated camera in PyBullet: exact pinhole intrinsics and an OpenCV camera pose.

Projection: a pixel ``(u, v)`` of OpenCV (origin at the centre of the top-left pixel) is the OpenGL
window coordinate ``(u + 0.5, v + 0.5)``; with that, the OpenGL projection matrix reproducing
``u = fx x/z + cx``, ``v = fy y/z + cy`` (principal point included) is
``[[2fx/W, 0, 1 - 2(cx+0.5)/W, 0], [0, 2fy/H, 2(cy+0.5)/H - 1, 0],
[0, 0, -(f+n)/(f-n), -2fn/(f-n)], [0, 0, -1, 0]]``.
Pose: the OpenGL camera frame is the OpenCV one turned by pi about x (``diag(1, -1, -1)``), so the view
matrix is ``diag(1, -1, -1, 1) @ inv(T_base_cam)``. Images are rendered with TinyRenderer (CPU) at a
configurable ``scale`` of the calibrated size; the intrinsics scale with the image (``s_x = W'/W``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lyrn_runtime.calibration_file import Calibration

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Lighting:
    """TinyRenderer lighting (direction in the base frame, colour, coefficients)."""

    direction: tuple = (0.3, -0.4, 1.0)
    color: tuple = (1.0, 1.0, 1.0)
    ambient: float = 0.55
    diffuse: float = 0.5
    specular: float = 0.1
    shadow: bool = False


def scaled_size(image_size: tuple, scale: float) -> tuple[int, int]:
    """(W', H') of a frame rendered at ``scale`` of the calibrated ``image_size`` (W, H)."""
    if not (0.0 < scale <= 2.0):
        raise ValueError(f"render scale must be in (0, 2], got {scale}")
    W, H = image_size
    return max(1, int(round(W * scale))), max(1, int(round(H * scale)))


def gl_projection(K: np.ndarray, image_size: tuple, near: float = 0.02, far: float = 5.0) -> np.ndarray:
    """OpenGL projection (4,4) reproducing the pinhole ``K`` for an image of ``image_size`` (W, H) px."""
    W, H = image_size
    fx, fy, s, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    return np.array(
        [
            [2 * fx / W, -2 * s / W, 1 - 2 * (cx + 0.5) / W, 0.0],
            [0.0, 2 * fy / H, 2 * (cy + 0.5) / H - 1, 0.0],
            [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )


def scale_intrinsics(K: np.ndarray, image_size: tuple, size: tuple) -> np.ndarray:
    """K of the same camera at another image size (pixel-centre convention kept)."""
    sx, sy = size[0] / image_size[0], size[1] / image_size[1]
    Ks = np.array(K, float)
    Ks[0, :] *= sx
    Ks[1, :] *= sy
    Ks[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    Ks[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return Ks


def gl_view(T_base_cam: np.ndarray) -> np.ndarray:
    """OpenGL view matrix (4,4) of an OpenCV camera at ``T_base_cam``."""
    return GL_FROM_CV @ np.linalg.inv(T_base_cam)


@dataclass
class SimCamera:
    """The simulated camera of a scene. ``read()`` mirrors ``lyrn_runtime.camera``: (frame BGR, t in s).

    ``clock`` returns simulated time (s); frames are produced at ``fps`` of that time: ``read`` renders
    a new frame when a new 1/fps tick has passed, otherwise it returns the last one.
    """

    calib: Calibration
    p: object
    client: int
    scale: float = 1.0
    fps: float = 50.0
    clock: Callable[[], float] | None = None
    T_base_cam: np.ndarray | None = None  # rendering pose (calibration pose plus jitter); None = calib
    lighting: Lighting = field(default_factory=Lighting)
    _last: tuple | None = None

    def __post_init__(self):
        scaled_size(self.calib.image_size, self.scale)
        if not (0.0 < self.fps <= 1000.0):
            raise ValueError(f"camera fps must be in (0, 1000], got {self.fps}")

    def size(self, scale: float | None = None) -> tuple[int, int]:
        return scaled_size(self.calib.image_size, self.scale if scale is None else scale)

    def render(self, scale: float | None = None) -> np.ndarray:
        """Full frame (H', W', 3) uint8 BGR at ``scale`` (default ``self.scale``) of the calibrated size."""
        p = self.p
        W, H = self.size(scale)
        T = self.calib.T_base_cam if self.T_base_cam is None else self.T_base_cam
        proj = gl_projection(scale_intrinsics(self.calib.K, self.calib.image_size, (W, H)), (W, H))
        L = self.lighting
        _, _, rgba, _, _ = p.getCameraImage(
            W,
            H,
            viewMatrix=gl_view(T).T.reshape(-1).tolist(),
            projectionMatrix=proj.T.reshape(-1).tolist(),
            renderer=p.ER_TINY_RENDERER,
            lightDirection=list(L.direction),
            lightColor=list(L.color),
            lightAmbientCoeff=L.ambient,
            lightDiffuseCoeff=L.diffuse,
            lightSpecularCoeff=L.specular,
            shadow=int(L.shadow),
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)
        return np.ascontiguousarray(rgba[:, :, 2::-1])

    def reset(self) -> None:
        """Forget the cached frame (called when the scene's clock restarts)."""
        self._last = None

    def read(self) -> tuple[np.ndarray, float]:
        """The current frame and its (simulated) timestamp in s."""
        t = self.clock() if self.clock is not None else time.monotonic()
        tick = np.floor(t * self.fps + 1e-9) / self.fps
        if self._last is None or tick > self._last[1]:
            self._last = (self.render(), float(tick))
        return self._last
