"""Frames as a cached backdrop of the static bodies plus a render of everything else, bit-identical to
rendering the whole scene.

TinyRenderer's cost is set by the screen area of each triangle's bounding box, not by what is visible:
the floor's and the table's few large triangles cover the whole crop, and at 128x128 they are more than
half of a frame's 8-9 ms (measured). Within a trajectory they do not change: the camera, its lighting and
the static bodies' looks are fixed between resets. So ``Backdrop`` renders the static bodies once per
(image size, intrinsics, camera pose, lighting, their colours), alone, keeping colour and depth, and each
frame renders only the other bodies (the static ones made transparent, which TinyRenderer skips) with a
segmentation mask and depth, then takes the other bodies' pixel wherever one was drawn in front of the
backdrop. That is TinyRenderer's own depth test, with one gap: the depth PyBullet returns is the z-buffer
(clip z, float32) mapped to OpenGL's non-linear depth and rounded to float32 (``returned_depth``), a
monotone map that folds some 50 z-buffer values near 1 m into one returned value, so it can merge two
surfaces a micron apart (a mug's wall meeting the table top). Where the two returned depths lie within
``DEPTH_TIE``, ``depth_order`` recovers every z-buffer value PyBullet maps to each, in its own float
arithmetic: when all of one lie nearer than all of the other the order is known and the frame is
composed; when they share a value it is not (TinyRenderer's tie goes to the body it draws later), and the
frame is rendered whole. On the first 40 Table III trajectories 23 % of the frames hold such a pixel
(mostly one, where a resting mug meets the table) and 89 % of those are ordered, so 2.5 % of the frames
are rendered whole (23 % if every tie were). A frame costs 2.8 against 8.4 ms (crop, 3-mug scene,
measured); ``tests/sim/test_backdrop.py`` checks the frames equal whole renders bit for bit, ordered ties,
look-alikes, noise textures, lifted and tilted mugs and a perturbed camera included.

One thing neither pass controls: where two visual shapes of one body meet at equal depth, TinyRenderer
keeps the one it draws later, and its draw order moves when ``changeVisualShape`` hides and restores a
body, so there two whole renders in a row can differ too (one pixel of a mug, 164 or 165 in red, in 2 of
the 233 frames of Table III trajectory 77). Runs stay deterministic for a given code, but a change in the
sequence of renders (this module's, a video's) can move such a pixel; on all 400 Table III trajectories
outcomes and frame counts stayed as they were, and two trajectories' error statistics moved in the 7th
digit.

Hiding a body sets its links' alpha to 0 and restores the colours read just before. A link whose visual
shapes have different colours cannot be restored (``changeVisualShape`` colours every shape of a link),
so a scene with such a body is rendered whole (``Backdrop.usable``); so is one with shadows, which fall
from the moving bodies onto the static ones.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

_HIDDEN = 0.0  # alpha of a hidden link
#: Returned depths this close are ordered by ``depth_order`` rather than compared (module doc): twice the
#: 5.4e-7 by which the float32 roundings of PyBullet's depth map can reverse two z-buffer values near
#: depth 1 (the largest reversal seen was 1.2e-7).
DEPTH_TIE = 1e-6
#: returned-depth steps (float32 ulps) scanned beyond the two values in ``depth_order``: PyBullet's
#: roundings move a returned depth by under 4 ulps from the exact map, so a clip z outside the scan maps
#: to neither value
_SCAN_ULPS = 8
_MAX_SCAN = 1 << 20  # clip z values scanned at most per pixel (a wider span is left unknown)
#: Views whose backdrops are kept (a loop that records a full-frame video beside the network's crop
#: alternates two)
VIEWS = 4


# --- PyBullet's depth map ------------------------------------------------------------------------------
def pybullet_near_far(projection: Sequence[float]) -> tuple[np.float32, np.float32]:
    """``(near, far)`` as TinyRenderer takes them from a column-major GL projection (16 values), in float32:
    ``m[14] / (m[10] - 1)`` and ``m[14] / (m[10] + 1)``."""
    m10, m14 = np.float32(projection[10]), np.float32(projection[14])
    one = np.float32(1.0)
    return np.float32(m14 / np.float32(m10 - one)), np.float32(m14 / np.float32(m10 + one))


def returned_depth(z_clip: np.ndarray, near: np.float32, far: np.float32) -> np.ndarray:
    """The depth ``getCameraImage`` returns for TinyRenderer z-buffer entries of clip z ``z_clip`` (float32),
    in PyBullet's own arithmetic: ``far (near + z)`` in float32 over ``2 far near + far z - near z`` in
    float64 (the products ``far z``, ``near z`` in float32), the quotient rounded to float32."""
    z = np.asarray(z_clip, np.float32)
    n, f = np.float32(near), np.float32(far)
    num = (f * (n + z)).astype(np.float64)
    den = 2.0 * np.float64(f) * np.float64(n) + (f * z).astype(np.float64) - (n * z).astype(np.float64)
    return (num / den).astype(np.float32)


def _clip_z(d: np.ndarray, near: float, far: float) -> np.ndarray:
    """Exact inverse of the depth map (float64): the clip z whose depth is ``d``."""
    n, f, d = float(near), float(far), np.asarray(d, np.float64)
    return f * n * (1.0 - 2.0 * d) / (d * (f - n) - f)


def depth_order(d_a: np.ndarray, d_b: np.ndarray, near: np.float32, far: np.float32) -> np.ndarray:
    """Per pixel (int8): -1 where every clip z that PyBullet maps to the returned depth ``d_a`` lies nearer
    the camera than every one it maps to ``d_b``, +1 where every one lies farther, 0 where it cannot tell
    (the two share a clip z, or the values fall outside what this handles: clip z <= 0, within 2 near
    planes of the camera, or a span over ``_MAX_SCAN`` values). Scans every float32 clip z whose exact
    depth lies within ``_SCAN_ULPS`` of the two values through ``returned_depth``."""
    a_all, b_all = np.asarray(d_a, np.float32).ravel(), np.asarray(d_b, np.float32).ravel()
    out = np.zeros(a_all.size, np.int8)
    down, up = np.float32(-1.0), np.float32(2.0)
    for i, (a, b) in enumerate(zip(a_all, b_all, strict=True)):
        lo, hi = min(a, b), max(a, b)
        for _ in range(_SCAN_ULPS):
            lo, hi = np.nextafter(lo, down), np.nextafter(hi, up)
        z0, z1 = _clip_z(np.array([lo, hi]), near, far)
        if not (np.isfinite(z0) and np.isfinite(z1) and 0.0 < z0 < z1):
            continue
        i0, i1 = np.array([z0, z1], np.float32).view(np.int32)
        if i1 - i0 > _MAX_SCAN:
            continue
        zs = np.arange(i0, i1 + 1, dtype=np.int32).view(np.float32)  # every float32 in [z0, z1]
        g = returned_depth(zs, near, far)
        if not (g[0] < min(a, b) and g[-1] > max(a, b)):  # the scan must bracket both values
            continue
        za, zb = zs[g == a], zs[g == b]
        if za.size == 0 or zb.size == 0:
            continue
        if za.max() < zb.min():
            out[i] = -1
        elif za.min() > zb.max():
            out[i] = 1
    return out


def _link_colours(p, client: int, body: int) -> dict[int, tuple] | None:
    """``{link: rgba}`` of ``body``'s visual shapes, or None when a link has shapes of different colours."""
    out: dict[int, tuple] = {}
    for v in p.getVisualShapeData(body, physicsClientId=client):
        link, rgba = int(v[1]), tuple(float(x) for x in v[7])
        if out.setdefault(link, rgba) != rgba:
            return None
    return out


def _set_colours(p, client: int, body: int, colours: dict[int, tuple], hide: bool) -> None:
    for link, rgba in colours.items():
        col = (*rgba[:3], _HIDDEN) if hide else rgba
        p.changeVisualShape(body, link, rgbaColor=list(col), physicsClientId=client)


class Backdrop:
    """The static bodies ``static`` of PyBullet client ``client`` drawn once per view; ``render`` composes a
    frame from it. ``draw(flags)`` renders the current view with TinyRenderer and returns
    ``getCameraImage``'s tuple (the caller fixes size, matrices and lighting)."""

    def __init__(self, p, client: int, static: Sequence[int]):
        self.p, self.client, self.static = p, client, tuple(static)
        self._views: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # key -> (rgba, depth), oldest first
        self.composed = self.whole = 0  # frames composed; frames left to a whole render (a depth tie)
        self.ordered = 0  # frames composed with a tie that depth_order ordered (counted in composed too)
        self.drawn = 0  # backdrops drawn

    def forget(self) -> None:
        """Drop the cached backdrops (the next frame of each view draws its own again)."""
        self._views.clear()

    def _others(self) -> list[int]:
        p, c = self.p, self.client
        ids = (p.getBodyUniqueId(i, physicsClientId=c) for i in range(p.getNumBodies(physicsClientId=c)))
        static = set(self.static)
        return [b for b in ids if b not in static]

    def _draw_without(self, hidden: dict[int, dict[int, tuple]], draw: Callable[[int], tuple], flags: int):
        """``draw(flags)`` with the bodies of ``hidden`` (body -> its link colours) transparent, their colours
        restored afterwards."""
        for b, cols in hidden.items():
            _set_colours(self.p, self.client, b, cols, hide=True)
        try:
            return draw(flags)
        finally:
            for b, cols in hidden.items():
                _set_colours(self.p, self.client, b, cols, hide=False)

    def render(self, view_key: tuple, draw: Callable[[int], tuple],
               near_far: tuple[np.float32, np.float32] | None = None) -> np.ndarray | None:
        """(H, W, 4) uint8 RGBA of the whole scene, or None when this frame cannot be composed (a link of
        mixed colours, a depth tie with the backdrop that ``depth_order`` cannot order; the caller renders
        it whole). ``view_key``: hashable, equal for equal size, intrinsics, camera pose and lighting;
        ``near_far``: the projection's ``pybullet_near_far`` (None: every tie is rendered whole)."""
        p, c = self.p, self.client
        static_colours = [_link_colours(p, c, b) for b in self.static]
        if any(s is None for s in static_colours):
            return None
        key = (view_key, tuple(tuple(sorted(s.items())) for s in static_colours))
        if key not in self._views:
            others = {b: _link_colours(p, c, b) for b in self._others()}
            if any(v is None for v in others.values()):
                return None
            _, _, rgba, depth, _ = self._draw_without(others, draw, p.ER_NO_SEGMENTATION_MASK)
            if len(self._views) >= VIEWS:
                del self._views[next(iter(self._views))]
            self._views[key] = (np.asarray(rgba, np.uint8).reshape(np.shape(depth) + (4,)),
                                np.asarray(depth, np.float32))
            self.drawn += 1
        back_rgba, back_depth = self._views[key]
        static = dict(zip(self.static, static_colours, strict=True))
        _, _, rgba, depth, seg = self._draw_without(static, draw, 0)
        rgba = np.asarray(rgba, np.uint8).reshape(back_rgba.shape)
        drawn, depth = np.asarray(seg) >= 0, np.asarray(depth, np.float32)
        front = drawn & (depth < back_depth)
        tie = drawn & (np.abs(depth - back_depth) <= DEPTH_TIE)
        if np.any(tie):  # the returned depths may not tell the order (module doc)
            order = None if near_far is None else depth_order(depth[tie], back_depth[tie], *near_far)
            if order is None or np.any(order == 0):
                self.whole += 1
                return None
            front[tie] = order < 0
            self.ordered += 1
        self.composed += 1
        out = back_rgba.copy()
        out[front] = rgba[front]
        return out
