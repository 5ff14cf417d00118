"""The calibrated camera in PyBullet: exact pinhole intrinsics and an OpenCV camera pose.

Projection: a pixel ``(u, v)`` of OpenCV (origin at the centre of the top-left pixel) is the OpenGL
window coordinate ``(u + 0.5, v + 0.5)``; with that, the OpenGL projection matrix reproducing
``u = fx x/z + cx``, ``v = fy y/z + cy`` (principal point included) is
``[[2fx/W, 0, 1 - 2(cx+0.5)/W, 0], [0, 2fy/H, 2(cy+0.5)/H - 1, 0],
[0, 0, -(f+n)/(f-n), -2fn/(f-n)], [0, 0, -1, 0]]``.
Pose: the OpenGL camera frame is the OpenCV one turned by pi about x (``diag(1, -1, -1)``), so the view
matrix is ``diag(1, -1, -1, 1) @ inv(T_base_cam)``. Images are rendered with TinyRenderer (CPU) at a
configurable ``scale`` of the calibrated size; the intrinsics scale with the image (``s_x = W'/W``).

Crop-only frames (``SimCamera.crop_frame``): a network reads only the calibrated crop ``(x0, y0, w, h)``
resized to its input, so the camera can render just that region, straight at the input size, with the
off-centre projection of ``crop_intrinsics`` (the crop's pixel edges on the image's edges). The frame it
returns keeps the calibrated aspect, so ``preprocess`` and ``Policy.step`` take it unchanged: it is the
calibrated frame at scale ``input_size / w`` (213x128 for the shipped camera and a 128 px input), black
except for the crop region, which holds the rendered crop; ``preprocess``'s crop is then exactly the
rendered image and its resize a same-size copy. Against the full frame rendered at
``network_render_scale`` and cropped and resized by ``preprocess``, the network image differs by a mean
1.5-2.7 grey levels per channel on 3-mug scenes, the same as two full-frame render scales differ from each
other (1.9-3.4): TinyRenderer does not antialias, and both are resamplings of the same view. A 2x
supersampled crop matches a full-resolution render better (1.2 against 3.1) but costs twice the 128 px
render; it is not used. TinyRenderer's cost grows with the pixel count (16,384 px against 30,016 at the
full frame's 224x134): a crop-only frame renders in 6.8-8.3 ms against 11.3-12.8 ms, and a closed-loop
frame, physics and inference included, costs 1.2-1.25x less (benchmarks/eval_throughput.py);
tests/sim/test_crop_render.py holds the image and network-output tolerances.

Every frame, crop or full, is drawn through ``backdrop`` when the scene gives one (``SimScene`` does): the
table, floor and wall once per view and reset, the rest each frame, the same pixels as a whole render
(``lyrn_runtime.sim.backdrop``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lyrn_runtime.calibration_file import Calibration
from lyrn_runtime.preprocess import CropResize
from lyrn_runtime.sim.backdrop import Backdrop, pybullet_near_far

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


def network_render_scale(input_size: int, crop_w: float) -> float:
    """Full-frame render scale for a network of ``input_size`` px that reads a crop ``crop_w`` px wide (in
    the calibrated frame): 5 % above ``input_size / crop_w``, so that the crop, rounded in the scaled
    frame, is never narrower than the input and ``preprocess`` always shrinks it (INTER_AREA); clamped
    to [0.1, 1] (TinyRenderer's cost grows with the pixel count, so no larger than needed)."""
    return min(1.0, max(0.1, 1.05 * input_size / crop_w))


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


def crop_intrinsics(K: np.ndarray, crop: tuple, size: tuple) -> np.ndarray:
    """K of a camera that sees only the region ``crop = (x0, y0, w, h)`` px of the frame ``K`` belongs to,
    imaged at ``size = (w', h')`` px: the crop's outer pixel edges fall on the image's edges, so pixel
    ``(i, j)`` of the result covers what ``cv2.resize`` of the crop to ``size`` averages into ``(i, j)``."""
    x0, y0, w, h = crop
    Kc = np.array(K, float)
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    return scale_intrinsics(Kc, (w, h), size)


def crop_frame_layout(cr: CropResize) -> tuple[tuple[int, int], tuple[int, int, int, int]]:
    """``((W', H'), (x0', y0', w', h'))``: the size of a crop-only frame for ``cr`` (the frame of
    ``cr.full_size`` at scale ``input_size / crop width``) and where ``preprocess`` crops it. With a square
    crop ``w' = h' = input_size`` and the resize is a same-size copy."""
    size = scaled_size(cr.full_size, cr.input_size / cr.crop[2])
    return size, cr.crop_at_scale(*size)


def gl_view(T_base_cam: np.ndarray) -> np.ndarray:
    """OpenGL view matrix (4,4) of an OpenCV camera at ``T_base_cam``."""
    return GL_FROM_CV @ np.linalg.inv(T_base_cam)


@dataclass
class SimCamera:
    """The simulated camera of a scene. ``read()`` mirrors ``lyrn_runtime.camera``: (frame BGR, t in s).

    ``clock`` returns simulated time (s); frames are produced at ``fps`` of that time: ``read`` renders
    a new frame when a new 1/fps tick has passed, otherwise it returns the last one. ``read`` returns the
    full frame at ``scale``, or the crop-only frame when ``crop_view`` is set (``set_network_view``).

    In a crop-only frame read by the loop, the grey level outside the crop is the frame's tick number
    modulo 256, a frame counter like the ones cameras embed in their pixels: the runtime's frozen-camera
    monitor (``lyrn_runtime.camera.FrozenFrameDetector``) stops the arm after 10 identical frames while the
    tool moves, relying on the arm in view to change the image, and the arm is often outside the crop (a
    constant border stopped the oracle's first table3 trajectory after 11 frames). A repeated frame (a
    frozen driver, ``lyrn_train.faults``) repeats its counter and is still caught.
    """

    calib: Calibration
    p: object
    client: int
    scale: float = 1.0
    fps: float = 50.0
    clock: Callable[[], float] | None = None
    T_base_cam: np.ndarray | None = None  # rendering pose (calibration pose plus jitter); None = calib
    lighting: Lighting = field(default_factory=Lighting)
    crop_view: CropResize | None = None  # set: ``read()`` returns ``crop_frame(crop_view)``, not a full frame
    backdrop: Backdrop | None = None  # the static bodies drawn once per view (lyrn_runtime.sim.backdrop)
    _last: tuple | None = None

    def __post_init__(self):
        scaled_size(self.calib.image_size, self.scale)
        if not (0.0 < self.fps <= 1000.0):
            raise ValueError(f"camera fps must be in (0, 1000], got {self.fps}")

    def size(self, scale: float | None = None) -> tuple[int, int]:
        return scaled_size(self.calib.image_size, self.scale if scale is None else scale)

    def render(self, scale: float | None = None) -> np.ndarray:
        """Full frame (H', W', 3) uint8 BGR at ``scale`` (default ``self.scale``) of the calibrated size."""
        W, H = self.size(scale)
        return self._render((W, H), scale_intrinsics(self.calib.K, self.calib.image_size, (W, H)))

    def render_crop(self, cr: CropResize, size: tuple[int, int] | None = None) -> np.ndarray:
        """Only the crop ``cr.crop`` (px of a frame of ``cr.full_size``), imaged at ``size`` (default
        ``input_size`` square): (h', w', 3) uint8 BGR."""
        size = (cr.input_size, cr.input_size) if size is None else tuple(size)
        K = scale_intrinsics(self.calib.K, self.calib.image_size, cr.full_size)
        return self._render(size, crop_intrinsics(K, cr.crop, size))

    def crop_frame(self, cr: CropResize, border: int = 0) -> np.ndarray:
        """A frame that ``preprocess(frame, cr)`` turns into the crop-only render (module doc): of the
        calibrated aspect, grey level ``border`` (0-255) outside the crop, ``render_crop`` where
        ``preprocess`` crops."""
        (W, H), (x0, y0, w, h) = crop_frame_layout(cr)
        frame = np.full((H, W, 3), border, np.uint8)
        frame[y0 : y0 + h, x0 : x0 + w] = self.render_crop(cr, (w, h))
        return frame

    def network_frame(self, cr: CropResize, crop_only: bool = True) -> np.ndarray:
        """A frame for a network that reads through ``cr``: ``crop_frame(cr)``, or (``crop_only`` False)
        the full frame at ``network_render_scale``."""
        return self.crop_frame(cr) if crop_only else self.render(self._network_scale(cr))

    def set_network_view(self, cr: CropResize, crop_only: bool = True) -> None:
        """Make ``read()`` serve ``network_frame(cr, crop_only)``; forgets the cached frame."""
        self.crop_view = cr if crop_only else None
        self.scale = self._network_scale(cr)
        self.reset()

    def _network_scale(self, cr: CropResize) -> float:
        W, H = cr.full_size
        Wc, Hc = self.calib.image_size
        if abs(W / H - Wc / Hc) > 0.02 * Wc / Hc:
            raise ValueError(f"crop frame {cr.full_size} does not have the camera's aspect {Wc}x{Hc}")
        return network_render_scale(cr.input_size, cr.crop[2] * Wc / W)

    def _render(self, size: tuple[int, int], K: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 BGR image of ``size = (W, H)`` px with intrinsics ``K`` at the camera pose."""
        p = self.p
        W, H = size
        T = self.calib.T_base_cam if self.T_base_cam is None else self.T_base_cam
        proj = gl_projection(K, (W, H))
        L = self.lighting
        view, projection = gl_view(T).T.reshape(-1).tolist(), proj.T.reshape(-1).tolist()
        light = ([float(v) for v in L.direction], [float(v) for v in L.color], float(L.ambient),
                 float(L.diffuse), float(L.specular))

        def draw(flags: int) -> tuple:
            return p.getCameraImage(
                W,
                H,
                viewMatrix=view,
                projectionMatrix=projection,
                renderer=p.ER_TINY_RENDERER,
                lightDirection=light[0],
                lightColor=light[1],
                lightAmbientCoeff=light[2],
                lightDiffuseCoeff=light[3],
                lightSpecularCoeff=light[4],
                shadow=int(L.shadow),
                flags=flags,
                physicsClientId=self.client,
            )

        rgba = None
        if self.backdrop is not None and not L.shadow:  # shadows fall from moving bodies on static ones
            key = (W, H, tuple(view), tuple(projection), tuple(light[0]), tuple(light[1]), *light[2:])
            rgba = self.backdrop.render(key, draw, pybullet_near_far(projection))
        if rgba is None:
            rgba = draw(p.ER_NO_SEGMENTATION_MASK)[2]
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)
        return np.ascontiguousarray(rgba[:, :, 2::-1])

    def reset(self) -> None:
        """Forget the cached frame and backdrop (called when the scene's clock restarts and its static
        bodies may change their looks)."""
        self._last = None
        if self.backdrop is not None:
            self.backdrop.forget()

    def read(self) -> tuple[np.ndarray, float]:
        """The current frame and its (simulated) timestamp in s."""
        t = self.clock() if self.clock is not None else time.monotonic()
        tick = np.floor(t * self.fps + 1e-9) / self.fps
        if self._last is None or tick > self._last[1]:
            if self.crop_view is None:
                frame = self.render()
            else:  # the border counts frames (class doc)
                frame = self.crop_frame(self.crop_view, int(round(tick * self.fps)) % 256)
            self._last = (frame, float(tick))
        return self._last
