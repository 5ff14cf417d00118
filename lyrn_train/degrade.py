"""Image degradations of the network image: occluders and the camera's blur, noise and compression.

Data generation (``DatagenConfig.occluders`` / ``DatagenConfig.sensor``) applies them to each sample's
network image (RGB uint8, ``input_size`` square, after ``preprocess``), an occluder first (an object in
front of the camera), then blur (optics), sensor noise and JPEG compression, each with its probability
and from the sample's own seed stream. The labels do not change: an occluder covers at most
``max_mug_cover`` of any mug's projected box, and the mug is still there.

Sizes are in network-input pixels and grey levels: the edge preset shrinks the 768 px crop 6x, which
averages full-resolution sensor noise down by about that factor, so ``noise_std`` is what survives at the
input. The occluder's placement (``occluder_box``) is the one of the ``occlusion`` shift
(``lyrn_train.shifts.draw_occluder``), which paints the whole reach's frames with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SensorConfig:
    """The camera's effects, each applied to a sample with its probability (0: never)."""

    blur_prob: float = 0.0
    blur_sigma: tuple = (0.3, 1.2)  # input px, Gaussian
    noise_prob: float = 0.0
    noise_std: tuple = (1.0, 8.0)  # grey levels, Gaussian per pixel and channel
    jpeg_prob: float = 0.0
    jpeg_quality: tuple = (30, 90)  # OpenCV JPEG quality, inclusive

    def __post_init__(self):
        for name in ("blur_prob", "noise_prob", "jpeg_prob"):
            if not (0.0 <= getattr(self, name) <= 1.0):
                raise ValueError(f"SensorConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        for name, lo, hi in (("blur_sigma", 0.0, 5.0), ("noise_std", 0.0, 50.0), ("jpeg_quality", 5, 100)):
            a, b = getattr(self, name)
            if not (lo <= a <= b <= hi):
                raise ValueError(f"SensorConfig.{name} must be (low, high) with {lo} <= low <= high <= {hi}, "
                                 f"got {(a, b)}")

    @property
    def on(self) -> bool:
        return any((self.blur_prob, self.noise_prob, self.jpeg_prob))


def apply_sensor(image: np.ndarray, cfg: SensorConfig, rng: np.random.Generator) -> tuple[np.ndarray, tuple]:
    """``image`` (H, W, 3) uint8 RGB -> (degraded copy, ``(blur sigma px, noise std, JPEG quality)``, 0 for an
    effect not applied). Every draw is made whatever applies, so the stream does not depend on the
    outcomes."""
    u = rng.random(3)
    sigma = rng.uniform(*cfg.blur_sigma)
    std = rng.uniform(*cfg.noise_std)
    quality = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
    noise = rng.standard_normal(image.shape, dtype=np.float32)
    out = image
    applied = [0.0, 0.0, 0.0]
    if u[0] < cfg.blur_prob:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
        applied[0] = sigma
    if u[1] < cfg.noise_prob:
        out = np.clip(np.rint(out.astype(np.float32) + std * noise), 0, 255).astype(np.uint8)
        applied[1] = std
    if u[2] < cfg.jpeg_prob:
        bgr = np.ascontiguousarray(out[..., ::-1])  # OpenCV's JPEG takes BGR (its YCbCr weights)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
        applied[2] = float(quality)
    return (out.copy() if out is image else out), tuple(applied)


@dataclass(frozen=True)
class OccluderConfig:
    """A rectangle in front of the camera over part of the network image, on a share of the samples."""

    prob: float = 0.0  # share of samples with an occluder (0: none)
    area: tuple = (0.05, 0.25)  # fraction of the image it covers
    max_mug_cover: float = 0.5  # largest fraction of any mug's projected box it may cover
    noise_fill: float = 0.5  # share of occluders filled with a noise pattern (the others: one colour)

    def __post_init__(self):
        if not (0.0 <= self.prob <= 1.0 and 0.0 <= self.noise_fill <= 1.0):
            raise ValueError(f"OccluderConfig.prob and noise_fill must be in [0, 1], got {self.prob}, "
                             f"{self.noise_fill}")
        lo, hi = self.area
        if not (0.0 < lo <= hi <= 0.5):
            raise ValueError(f"OccluderConfig.area must be (low, high) with 0 < low <= high <= 0.5, "
                             f"got {(lo, hi)}")
        if not (0.0 < self.max_mug_cover <= 1.0):
            raise ValueError(f"OccluderConfig.max_mug_cover must be in (0, 1], got {self.max_mug_cover}")


def box_cover(box, m) -> float:
    """Fraction of box ``m`` (x0, y0, x1, y1) that ``box`` covers."""
    ix = max(0.0, min(box[2], m[2]) - max(box[0], m[0]))
    iy = max(0.0, min(box[3], m[3]) - max(box[1], m[1]))
    area = max((m[2] - m[0]) * (m[3] - m[1]), 1e-12)
    return float(ix * iy / area)


def occluder_box(rng: np.random.Generator, area: tuple, mug_boxes: list, max_cover: float,
                 tries: int = 200) -> tuple[tuple, float, float]:
    """A rectangle of area drawn from ``area`` (fractions of the image), aspect 0.5-2, uniform position
    inside the image, covering at most ``max_cover`` of any of ``mug_boxes`` (fractions, (x0, y0, x1, y1));
    after ``tries`` draws the one covering least. Returns ``(box, mug cover, area)``."""
    best = None
    for _ in range(tries):
        f, aspect = rng.uniform(*area), np.exp(rng.uniform(np.log(0.5), np.log(2.0)))
        w, h = min(1.0, np.sqrt(f * aspect)), min(1.0, np.sqrt(f / aspect))
        u0, v0 = rng.uniform(0.0, 1.0 - w), rng.uniform(0.0, 1.0 - h)
        box = (float(u0), float(v0), float(u0 + w), float(v0 + h))
        cover = max((box_cover(box, m) for m in mug_boxes), default=0.0)
        if best is None or cover < best[1]:
            best = (box, cover, float(w * h))
        if cover <= max_cover:
            break
    return best


def apply_occluder(image: np.ndarray, cfg: OccluderConfig, mug_boxes: list,
                   rng: np.random.Generator) -> tuple[np.ndarray, tuple | None]:
    """``image`` (S, S, 3) uint8 -> (copy with an occluder painted with probability ``cfg.prob``, its box in
    fractions of the image or None). ``mug_boxes``: the mugs' projected boxes in fractions."""
    u = rng.random()
    if u >= cfg.prob:
        return image, None
    box, _, _ = occluder_box(rng, cfg.area, mug_boxes, cfg.max_mug_cover)
    S = image.shape[0]
    x0, y0, x1, y1 = (int(round(v * S)) for v in box)
    out = image.copy()
    region = out[y0:y1, x0:x1]  # a view: painting it paints out
    h, w = region.shape[:2]
    a, b = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
    if rng.random() < cfg.noise_fill and h > 0 and w > 0:
        v = cv2.resize(rng.uniform(0, 1, (4, 4)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        region[...] = np.clip(a + (b - a) * np.clip(v, 0, 1)[..., None], 0, 255).astype(np.uint8)
    else:
        region[...] = a.astype(np.uint8)
    return out, box


__all__ = ["OccluderConfig", "SensorConfig", "apply_occluder", "apply_sensor", "box_cover", "occluder_box"]
