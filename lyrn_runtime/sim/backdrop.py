"""Frames as a cached backdrop of the static bodies plus a render of everything else, bit-identical to
rendering the whole scene.

TinyRenderer's cost is set by the screen area of each triangle's bounding box, not by what is visible:
the floor's and the table's few large triangles cover the whole crop, and at 128x128 they are more than
half of a frame's 8-9 ms (measured). Within a trajectory they do not change: the camera, its lighting and
the static bodies' looks are fixed between resets. So ``Backdrop`` renders the static bodies once per
(image size, intrinsics, camera pose, lighting, their colours), alone, keeping colour and depth, and each
frame renders only the other bodies (the static ones made transparent, which TinyRenderer skips) with a
segmentation mask and depth, then takes the other bodies' pixel wherever one was drawn in front of the
backdrop. That is TinyRenderer's own depth test, with one gap: the depth PyBullet returns is the
z-buffer mapped to OpenGL's non-linear depth in float32, a monotone map that can merge two values a
micron apart (a mug's wall meeting the table top). Strictly nearer there is strictly nearer in the
z-buffer, and strictly farther strictly farther; an equal value does not tell which one TinyRenderer
kept (``DEPTH_TIE``), so a frame with such a pixel is rendered whole: 19 % of the frames of the first 16
Table III trajectories, 24 % of the first 8 dynamic ones, mostly one pixel where a resting mug's wall
meets the table. A frame costs 2.8 against 8.4 ms (crop, 3-mug scene, measured);
``tests/sim/test_backdrop.py`` checks the frames equal whole renders bit for bit, look-alikes, noise
textures, lifted and tilted mugs and a perturbed camera included.

Hiding a body sets its links' alpha to 0 and restores the colours read just before. A link whose visual
shapes have different colours cannot be restored (``changeVisualShape`` colours every shape of a link),
so a scene with such a body is rendered whole (``Backdrop.usable``); so is one with shadows, which fall
from the moving bodies onto the static ones.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

_HIDDEN = 0.0  # alpha of a hidden link
#: Returned depths this close leave TinyRenderer's choice unknown (module doc): twice the 5.4e-7 by which
#: the float32 roundings of PyBullet's depth map can reverse two z-buffer values near depth 1 (the
#: largest reversal seen was 1.2e-7).
DEPTH_TIE = 1e-6
#: Views whose backdrops are kept (a loop that records a full-frame video beside the network's crop
#: alternates two)
VIEWS = 4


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

    def render(self, view_key: tuple, draw: Callable[[int], tuple]) -> np.ndarray | None:
        """(H, W, 4) uint8 RGBA of the whole scene, or None when this frame cannot be composed (a link of
        mixed colours, a depth tie with the backdrop; the caller renders it whole). ``view_key``:
        hashable, equal for equal size, intrinsics, camera pose and lighting."""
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
        if np.any(drawn & (np.abs(depth - back_depth) <= DEPTH_TIE)):  # order unknown (module doc)
            self.whole += 1
            return None
        self.composed += 1
        front = drawn & (depth < back_depth)
        out = back_rgba.copy()
        out[front] = rgba[front]
        return out
