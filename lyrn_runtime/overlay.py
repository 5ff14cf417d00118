"""The annotated video of a closed-loop run (``lyrn run --video``, ``make demo``).

Each frame shows, at a glance (``VideoOverlay.compose``):
- a header: robot time, the policy's status (and recovery phase), the followed cluster's predicted V,
  the largest commanded joint speed and the cell / cluster counts;
- the camera view with the network's crop (grey box), the kept cells (IoC above the model's threshold)
  filled with their cluster's colour and the followed cluster outlined thick and marked with a cross;
- a third-person view of the arm and the mugs (``overview``, e.g. ``lyrn_runtime.sim.overview``);
- a legend: each cluster's colour and mean predicted V, and what the marks mean;
- two traces on one fixed time axis (0 to the run's last frame, ticks in s): the followed cluster's V
  (signed, on a symmetric-log axis that is linear within +-``V_LINEAR`` so negative predictions show
  as what they are, drawn in red) and max_i |qd_i| of the command (rad/s, linear axis).
Frames are composed when written, so the time axis is the whole run's from the first frame on.

Video: the first codec of ``video.CODECS`` this OpenCV writes (H.264, else VP9, else ``mp4v`` with a
note on stderr).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.command import Status, recovery_phase
from lyrn_runtime.video import CODECS, video_codec

PALETTE = [
    (60, 180, 75),
    (75, 25, 230),
    (25, 225, 255),
    (200, 130, 0),
    (48, 130, 245),
    (180, 30, 145),
    (240, 240, 70),
    (230, 50, 240),
    (60, 245, 210),
    (212, 190, 250),
]  # BGR, distinct
STATUS_COLOUR = {
    Status.TRACKING: (90, 220, 90),
    Status.NO_TARGET: (40, 200, 240),
    Status.CONVERGED: (240, 200, 60),
    Status.STOPPED: (60, 60, 240),
}
#: The symmetric-log V axis is linear within +-V_LINEAR (dimensionless cLf value): the network's V near a
#: converged reach is noise of a few 1e-4 around 0, drawn as a small band around the zero line.
V_LINEAR = 1e-4
FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


def symlog(v: np.ndarray | float, lin: float = V_LINEAR) -> np.ndarray:
    """``sign(v) log10(1 + |v| / lin)``: monotone, odd, linear near 0, logarithmic far from it."""
    v = np.asarray(v, float)
    return np.sign(v) * np.log10(1.0 + np.abs(v) / lin)


@dataclass
class _Step:
    """What one policy step contributes to the video (data for the traces, an image every ``keep``)."""

    t: float
    V: float  # nan without a target
    qd_max: float  # rad/s
    status: Status
    phase: str | None
    n_cells: int
    clusters: int
    chosen: int | None
    cluster_V: np.ndarray
    cells: np.ndarray
    labels: np.ndarray
    image: np.ndarray | None = None
    overview: np.ndarray | None = field(default=None, repr=False)


class VideoOverlay:
    """``on_frame`` callback collecting a run's annotated frames; ``write(path)`` encodes the video.

    ``crop`` (x0, y0, w, h) and ``full_size`` (W, H) are the network crop and the calibrated frame size
    in px, ``grid`` the model's grid. ``fps``: the camera rate of the calls, Hz; every ``keep``-th call
    becomes a video frame (``fps / keep`` frames per second, real time), every call a trace point.
    ``overview``: ``overview((W, H)) -> BGR image`` of a third-person camera, called for every
    ``overview_every``-th video frame (the panel repeats in between). ``width``: frame width, px (>= 960).
    ``trace_h``: height of the trace panels, px.
    """

    def __init__(
        self,
        crop,
        full_size,
        grid: int,
        fps: float = 50.0,
        trace_h: int = 170,
        overview: Callable[[tuple[int, int]], np.ndarray] | None = None,
        overview_every: int = 2,
        keep: int = 1,
        width: int = 960,
    ):
        if width < 960 or width % 2:
            raise ValueError(f"width must be an even number >= 960 px, got {width}")
        if keep < 1 or overview_every < 1:
            raise ValueError(f"keep and overview_every must be >= 1, got {keep}, {overview_every}")
        self.crop, self.full_size, self.grid, self.fps, self.trace_h = crop, full_size, grid, fps, trace_h
        self.overview, self.overview_every, self.keep, self.width = overview, overview_every, keep, width
        pw = width // 2
        self.panel = (pw, 2 * round(pw * full_size[1] / full_size[0] / 2))  # (W, H) of each view, px
        self.steps: list[_Step] = []
        self._last_overview: np.ndarray | None = None
        self._n_images = 0
        self.codec: str | None = None

    # --- collecting ------------------------------------------------------------------------------
    def __call__(self, frame, cmd, q, t) -> None:
        qd = np.asarray(cmd.qd, float)
        s = _Step(
            t=float(t),
            V=np.nan if cmd.clf is None else float(cmd.clf),
            qd_max=float(np.max(np.abs(qd))) if qd.size else 0.0,
            status=cmd.status,
            phase=recovery_phase(cmd),
            n_cells=int(cmd.n_cells),
            clusters=int(cmd.clusters),
            chosen=None if cmd.chosen is None else int(cmd.chosen),
            cluster_V=np.asarray(cmd.cluster_V, float).copy(),
            cells=np.asarray(cmd.cells).copy(),
            labels=np.asarray(cmd.labels).copy(),
        )
        if len(self.steps) % self.keep == 0:
            s.image = np.asarray(frame).copy()
            if self.overview is not None and (
                self._last_overview is None or self._n_images % self.overview_every == 0
            ):
                self._last_overview = np.asarray(self.overview(self.panel))
            s.overview = self._last_overview
            self._n_images += 1
        self.steps.append(s)

    @property
    def frames(self) -> list[np.ndarray]:
        """Every video frame, composed (memory: one full frame each; ``write`` streams instead)."""
        return [self.compose(i) for i in self.frame_indices()]

    def frame_indices(self) -> list[int]:
        """Indices into ``steps`` of the steps that carry an image (the video frames)."""
        return [i for i, s in enumerate(self.steps) if s.image is not None]

    # --- composing -------------------------------------------------------------------------------
    def compose(self, i: int) -> np.ndarray:
        """The video frame of step ``i`` (which must carry an image): (H, width, 3) uint8 BGR."""
        s = self.steps[i]
        if s.image is None:
            raise ValueError(f"step {i} has no image (every {self.keep}-th step has one)")
        pw, ph = self.panel
        top = np.hstack([self._camera_panel(s), self._overview_panel(s)])
        traces = np.hstack([self._v_trace(i, pw), self._qd_trace(i, self.width - pw)])
        out = np.vstack([self._header(s), top, self._legend(s), traces])
        return out if out.shape[0] % 2 == 0 else np.vstack([out, np.zeros((1, self.width, 3), np.uint8)])

    def _header(self, s: _Step) -> np.ndarray:
        import cv2

        img = np.full((30, self.width, 3), 25, np.uint8)
        col = STATUS_COLOUR.get(s.status, (230, 230, 230))
        v = "none" if not np.isfinite(s.V) else f"{s.V:+.2e}"
        txt = f"t {s.t:5.2f} s"
        cv2.putText(img, txt, (8, 21), FONT, 0.55, (235, 235, 235), 1, cv2.LINE_AA)
        status = str(s.status) + (f" ({s.phase})" if s.phase else "")
        cv2.putText(img, status, (110, 21), FONT, 0.55, col, 1, cv2.LINE_AA)
        rest = (f"V^ {v}   max|qd| {s.qd_max:.2f} rad/s   {s.n_cells} cells kept, {s.clusters} clusters")
        cv2.putText(img, rest, (330, 21), FONT, 0.5, (235, 235, 235), 1, cv2.LINE_AA)
        return img

    def _camera_panel(self, s: _Step) -> np.ndarray:
        import cv2

        pw, ph = self.panel
        img = cv2.resize(s.image, (pw, ph), interpolation=cv2.INTER_LINEAR)
        sx, sy = pw / self.full_size[0], ph / self.full_size[1]
        x0, y0, w, h = self.crop
        cw, ch = w * sx / self.grid, h * sy / self.grid
        ox, oy = x0 * sx, y0 * sy
        cv2.rectangle(img, (int(ox), int(oy)), (int(ox + w * sx), int(oy + h * sy)), (190, 190, 190), 1)
        fill = img.copy()
        boxes = []
        for (r, c), lab in zip(s.cells, s.labels, strict=False):
            p0 = (int(round(ox + c * cw)), int(round(oy + r * ch)))
            p1 = (int(round(ox + (c + 1) * cw)), int(round(oy + (r + 1) * ch)))
            col = PALETTE[int(lab) % len(PALETTE)]
            cv2.rectangle(fill, p0, p1, col, -1)
            boxes.append((p0, p1, col, s.chosen is not None and int(lab) == s.chosen))
        img = cv2.addWeighted(fill, 0.45, img, 0.55, 0)
        centre = []
        for p0, p1, col, chosen in boxes:
            cv2.rectangle(img, p0, p1, col, 3 if chosen else 1)
            if chosen:
                centre.append(((p0[0] + p1[0]) / 2, (p0[1] + p1[1]) / 2))
        if centre:
            cx, cy = np.mean(centre, axis=0)
            cv2.drawMarker(img, (int(cx), int(cy)), (255, 255, 255), cv2.MARKER_CROSS, 22, 2)
            cv2.putText(img, "followed", (int(cx) + 12, int(cy) - 10), FONT, 0.45, (255, 255, 255), 1,
                        cv2.LINE_AA)
        _label(img, "camera (policy input)")
        return img

    def _overview_panel(self, s: _Step) -> np.ndarray:
        import cv2

        pw, ph = self.panel
        pw = self.width - pw
        if s.overview is None:
            img = np.full((ph, pw, 3), 45, np.uint8)
            cv2.putText(img, "no third-person view", (20, ph // 2), FONT, 0.6, (160, 160, 160), 1)
        else:
            img = cv2.resize(s.overview, (pw, ph), interpolation=cv2.INTER_LINEAR)
        _label(img, "third-person view")
        return img

    def _legend(self, s: _Step) -> np.ndarray:
        import cv2

        img = np.full((44, self.width, 3), 35, np.uint8)
        x = 8
        cv2.putText(img, "kept cells by cluster (mean V^):", (x, 17), FONT, 0.45, (220, 220, 220), 1,
                    cv2.LINE_AA)
        x += 250
        labels = sorted({int(v) for v in s.labels})
        if not labels:
            cv2.putText(img, "none", (x, 17), FONT, 0.45, (160, 160, 160), 1, cv2.LINE_AA)
        for j, k in enumerate(labels):
            if x + 95 > self.width - 60:
                cv2.putText(img, f"+{len(labels) - j} more", (x, 18), FONT, 0.45, (200, 200, 200), 1,
                            cv2.LINE_AA)
                break
            col = PALETTE[k % len(PALETTE)]
            cv2.rectangle(img, (x, 6), (x + 14, 20), col, -1)
            if k == s.chosen:
                cv2.rectangle(img, (x - 2, 4), (x + 16, 22), (255, 255, 255), 1)
            v = f"{s.cluster_V[k]:.1e}" if k < len(s.cluster_V) else "?"
            cv2.putText(img, f"{k}: {v}", (x + 20, 18), FONT, 0.45, (220, 220, 220), 1, cv2.LINE_AA)
            x += 95
        cv2.putText(
            img,
            "thick outline + cross = followed cluster (smallest V^);  grey box = network crop;  "
            "V^ = predicted cLf value (dimensionless)",
            (8, 37), FONT, 0.42, (200, 200, 200), 1, cv2.LINE_AA,
        )
        return img

    # --- traces ----------------------------------------------------------------------------------
    def _t_axis(self) -> float:
        """The fixed time axis' end, s: the last step's time (at least 1 s)."""
        return max(1.0, self.steps[-1].t if self.steps else 1.0)

    def _trace_frame(self, w: int, title: str):
        """A blank trace panel and its plot box (x0, y0, x1, y1) with the time ticks drawn."""
        import cv2

        h = self.trace_h
        img = np.full((h, w, 3), 18, np.uint8)
        box = (56, 22, w - 10, h - 22)
        cv2.rectangle(img, box[:2], box[2:], (90, 90, 90), 1)
        cv2.putText(img, title, (8, 15), FONT, 0.45, (230, 230, 230), 1, cv2.LINE_AA)
        T = self._t_axis()
        step = next(d for d in (0.5, 1, 2, 5, 10, 20, 50, 100, 1e9) if T / d <= 10)
        for k in range(int(T / step) + 1):
            x = int(box[0] + (box[2] - box[0]) * k * step / T)
            cv2.line(img, (x, box[3]), (x, box[3] + 4), (150, 150, 150), 1)
            lab = f"{k * step:g}"
            cv2.putText(img, lab, (x - 6, box[3] + 16), FONT, 0.38, (170, 170, 170), 1, cv2.LINE_AA)
        cv2.putText(img, "t (s)", (8, h - 6), FONT, 0.38, (170, 170, 170), 1, cv2.LINE_AA)
        return img, box

    def _xs(self, i: int, box) -> np.ndarray:
        t = np.array([s.t for s in self.steps[: i + 1]])
        return box[0] + (box[2] - box[0]) * t / self._t_axis()

    def _v_trace(self, i: int, w: int) -> np.ndarray:
        import cv2

        title = f"V^ of the followed cluster (symlog, linear for |V^| < {V_LINEAR:.0e})"
        img, box = self._trace_frame(w, title)
        allv = np.array([s.V for s in self.steps], float)
        fin = allv[np.isfinite(allv)]
        hi = symlog(max(1.0, float(fin.max()) if fin.size else 1.0))
        lo = -symlog(max(1e-3, -float(fin.min()) if fin.size and fin.min() < 0 else 1e-3))

        def y(v):
            return box[3] - (box[3] - box[1]) * (symlog(v) - lo) / (hi - lo)

        for tick in (-1e-2, -1e-3, 0.0, 1e-3, 1e-2, 1e-1, 1.0, 10.0):
            if lo <= symlog(tick) <= hi:
                yy = int(y(tick))
                col = (120, 120, 120) if tick == 0 else (55, 55, 55)
                cv2.line(img, (box[0], yy), (box[2], yy), col, 1)
                lab = "0" if tick == 0 else f"{tick:.0e}".replace("e-0", "e-").replace("e+00", "")
                cv2.putText(img, lab, (4, yy + 4), FONT, 0.36, (170, 170, 170), 1, cv2.LINE_AA)
        v = allv[: i + 1]
        xs, ys = self._xs(i, box), y(np.where(np.isfinite(v), v, 0.0))
        for k in range(1, len(v)):
            if np.isfinite(v[k]) and np.isfinite(v[k - 1]):
                col = (60, 60, 235) if v[k] < 0 or v[k - 1] < 0 else (40, 230, 240)
                cv2.line(img, (int(xs[k - 1]), int(ys[k - 1])), (int(xs[k]), int(ys[k])), col, 2, cv2.LINE_AA)
        cv2.line(img, (int(xs[-1]), box[1]), (int(xs[-1]), box[3]), (200, 200, 200), 1)
        cv2.putText(img, "red: V^ < 0", (w - 95, 15), FONT, 0.4, (60, 60, 235), 1, cv2.LINE_AA)
        return img

    def _qd_trace(self, i: int, w: int) -> np.ndarray:
        import cv2

        img, box = self._trace_frame(w, "max_i |qd_i| commanded (rad/s)")
        top = max(0.2, max(s.qd_max for s in self.steps))
        step = next(d for d in (0.05, 0.1, 0.2, 0.25, 0.5, 1.0, 2.0) if top / d <= 5)
        top = step * np.ceil(top / step)

        def y(v):
            return box[3] - (box[3] - box[1]) * np.asarray(v) / top

        for k in range(int(round(top / step)) + 1):
            yy = int(y(k * step))
            cv2.line(img, (box[0], yy), (box[2], yy), (55, 55, 55), 1)
            cv2.putText(img, f"{k * step:g}", (8, yy + 4), FONT, 0.36, (170, 170, 170), 1, cv2.LINE_AA)
        xs, ys = self._xs(i, box), y([s.qd_max for s in self.steps[: i + 1]])
        pts = np.stack([xs, ys], 1).astype(np.int32)
        cv2.polylines(img, [pts], False, (240, 170, 60), 2, cv2.LINE_AA)
        cv2.line(img, (int(xs[-1]), box[1]), (int(xs[-1]), box[3]), (200, 200, 200), 1)
        return img

    # --- writing ---------------------------------------------------------------------------------
    def write(self, path: str | os.PathLike) -> str | None:
        """Encode the video at ``path`` atomically (temporary file in the same folder, then rename; mode
        0644) with ``video_codec()``; returns the codec's name (None without frames) and notes a codec
        browsers do not play on stderr."""
        import cv2

        from lyrn_runtime.atomic import atomic_path

        idx = self.frame_indices()
        if not idx:
            return None
        fourcc, name, web = video_codec()
        first = self.compose(idx[0])
        H, W = first.shape[:2]
        with atomic_path(path, suffix=Path(path).suffix or ".mp4") as tmp:
            vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), self.fps / self.keep, (W, H))
            if not vw.isOpened():
                raise click.ClickException(f"OpenCV cannot write video {path}")
            vw.write(first)
            for i in idx[1:]:
                vw.write(self.compose(i))
            vw.release()
        if not web:
            click.echo(f"note: {path} is {name} ({fourcc}): this OpenCV has no H.264 or VP9 encoder, and "
                       f"most browsers do not play {name}; VLC or ffplay do", err=True)
        self.codec = name
        return name

    def strip(self, n: int = 4, columns: int = 2) -> np.ndarray:
        """``n`` video frames evenly spread over the run (the last included), tiled ``columns`` wide."""
        idx = self.frame_indices()
        if not idx:
            raise ValueError("no frames")
        pick = [idx[int(round(k))] for k in np.linspace(0, len(idx) - 1, min(n, len(idx)))]
        tiles = [self.compose(i) for i in pick]
        while len(tiles) % columns:
            tiles.append(np.zeros_like(tiles[0]))
        rows = [np.hstack(tiles[r : r + columns]) for r in range(0, len(tiles), columns)]
        return np.vstack(rows)


def _label(img: np.ndarray, text: str) -> None:
    import cv2

    cv2.rectangle(img, (0, 0), (len(text) * 9 + 12, 22), (25, 25, 25), -1)
    cv2.putText(img, text, (6, 16), FONT, 0.5, (235, 235, 235), 1, cv2.LINE_AA)


__all__ = ["CODECS", "PALETTE", "STATUS_COLOUR", "V_LINEAR", "VideoOverlay", "symlog", "video_codec"]
