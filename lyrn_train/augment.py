"""The augmentation of paper IV-C (``Augment``, seeded by a numpy Generator, applied per batch by
``LyrnDataset.batch``):
- geometry, one 2x3 affine per sample, ``cv2.warpAffine`` (bilinear, zero fill): a rescale by
  s in [0.95, 1.05] about the image centre, then a crop (s > 1) or pad (s < 1) back to the original size
  at a random offset (up to |s - 1| * S_in / 2 px per axis), then a rotation in [-1.5, 1.5] deg about the
  centre. The cLf labels (V, u, JtQJ, q) do not change: the transform imitates calibration error.
- colour, on the float batch in torch: brightness, contrast and saturation factors in [0.9, 1.1] and a
  hue rotation of up to +-0.05 turn (10 % of the +-0.5 turn range) done as a rotation of the chroma plane
  in YIQ (a linear approximation of an HSV hue shift), then clamp to [0, 1].

How the IoC target follows the geometry: the dataset stores no boxes, only the per-cell ``ioc`` (the
covered fraction of each cell) and ``owner``. Each instance k gets a coverage field at pixel resolution,
``ioc * (owner == k)`` held constant over each cell; that field is warped with the image's affine
(nearest neighbour, so box edges stay sharp and no coverage leaks into neighbouring cells) and averaged
back over each cell, which is the IoC of the warped coverage (exact for cells that were fully
covered or empty, a sub-cell approximation at box edges). The new ``ioc`` is the maximum over instances
and the new ``owner`` the argmax (-1 where the warped ioc is below 1e-3), so every object cell keeps a
valid owner and its target (V, u) comes from the instance now covering it. The identity transform
returns the stored maps unchanged. A secondary instance that shared a cell with the owner is dropped
from that cell (the stored data keep only the owner). Because a partly covered cell is treated as
uniformly covered, a sub-cell shift spills a little coverage into the next cell: on generated edge data
an augmented batch has ~23 % more object cells than the stored maps (90 % of the new ones with IoC
< 0.16; they take their owner's (V, u), the right target there) and ~3.5 % fewer cells above 0.6.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

IOC_FLOOR = 1e-3  # warped IoC below this is treated as empty


def random_affine(
    rng: np.random.Generator, size: int, scale=(0.95, 1.05), max_deg: float = 1.5
) -> np.ndarray:
    """2x3 affine (output <- input pixels): rescale, crop/pad at a random offset, rotate (see module doc)."""
    s = rng.uniform(*scale)
    c = (size - 1) / 2.0
    slack = abs(s - 1.0) * size / 2.0
    tx, ty = rng.uniform(-slack, slack, size=2)
    A = np.array([[s, 0, (1 - s) * c + tx], [0, s, (1 - s) * c + ty], [0, 0, 1]])
    R = np.vstack([cv2.getRotationMatrix2D((c, c), rng.uniform(-max_deg, max_deg), 1.0), [0, 0, 1]])
    return (R @ A)[:2]


def warp_ioc(ioc: np.ndarray, owner: np.ndarray, M: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Warp one sample's (S, S) ``ioc`` / ``owner`` maps with the image affine ``M`` (see module doc)."""
    S = ioc.shape[0]
    st = size // S
    ids = [k for k in np.unique(owner) if k >= 0]
    if not ids:
        return ioc.copy(), owner.copy()
    fields = []
    for k in ids:
        pix = np.kron(np.where(owner == k, ioc, 0.0).astype(np.float32), np.ones((st, st), np.float32))
        w = cv2.warpAffine(pix, M, (size, size), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        fields.append(w.reshape(S, st, S, st).mean(axis=(1, 3)))  # (S, S)
    f = np.stack(fields)  # (n_ids, S, S)
    best = f.argmax(0)
    new_ioc = f.max(0)
    new_owner = np.asarray(ids, np.int8)[best]
    empty = new_ioc < IOC_FLOOR
    new_ioc[empty], new_owner[empty] = 0.0, -1
    return new_ioc.astype(np.float32), new_owner


@dataclass(frozen=True)
class AugmentDraw:
    """The random part of ``Augment`` for B samples: ``affine`` (B, 2, 3) image affines and ``colour``
    (4, B) brightness, contrast and saturation factors and the hue draw in [-1, 1]."""

    affine: np.ndarray
    colour: np.ndarray

    def take(self, rows) -> AugmentDraw:
        """The draws of samples ``rows`` (a slice or indices into the B samples)."""
        return AugmentDraw(self.affine[rows], self.colour[:, rows])


class Augment:
    """Paper IV-C augmentation; bounds are the paper's (see module doc). ``draw`` takes every random
    number of a batch from the Generator (the affines sample by sample, then the colour factors), so a
    batch's augmentation is the same whether it is applied whole or in parts (``AugmentDraw.take``)."""

    def __init__(self, scale=(0.95, 1.05), max_deg: float = 1.5, jitter: float = 0.1, hue_turn: float = 0.05):
        if not (0 < scale[0] <= 1 <= scale[1]):
            raise ValueError(f"scale range must contain 1 and be positive, got {scale}")
        if max_deg < 0 or not (0 <= jitter < 1) or not (0 <= hue_turn <= 0.5):
            raise ValueError(
                f"need max_deg >= 0, 0 <= jitter < 1, 0 <= hue_turn <= 0.5; got "
                f"{max_deg}, {jitter}, {hue_turn}"
            )
        self.scale, self.max_deg, self.jitter, self.hue_turn = scale, max_deg, jitter, hue_turn

    def draw(self, rng: np.random.Generator, n: int, size: int) -> AugmentDraw:
        """The transforms of ``n`` samples of ``size`` px."""
        affine = np.array([random_affine(rng, size, self.scale, self.max_deg) for _ in range(n)])
        j = self.jitter
        colour = np.concatenate([rng.uniform(1 - j, 1 + j, size=(3, n)), rng.uniform(-1, 1, size=(1, n))])
        return AugmentDraw(affine.reshape(n, 2, 3), colour.astype(np.float32))

    def geometry(self, image: np.ndarray, ioc: np.ndarray, owner: np.ndarray, rng: np.random.Generator):
        """(B, S_in, S_in, 3) uint8, (B, S, S), (B, S, S) -> warped copies, affines drawn from ``rng``."""
        size = image.shape[1]
        affine = np.array([random_affine(rng, size, self.scale, self.max_deg) for _ in range(len(image))])
        return self.apply_geometry(image, ioc, owner, affine.reshape(len(image), 2, 3))

    def apply_geometry(self, image: np.ndarray, ioc: np.ndarray, owner: np.ndarray, affine: np.ndarray):
        """``geometry`` with the affines (B, 2, 3) given."""
        size = image.shape[1]
        img, io, ow = np.empty_like(image), np.empty_like(ioc), np.empty_like(owner)
        for b in range(image.shape[0]):
            M = affine[b]
            img[b] = cv2.warpAffine(
                image[b],
                M,
                (size, size),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=(0, 0, 0),
            )
            io[b], ow[b] = warp_ioc(ioc[b], owner[b], M, size)
        return img, io, ow

    def colour(self, x: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """``apply_colour`` with the factors drawn from ``rng``."""
        B, j = x.shape[0], self.jitter
        f = np.concatenate([rng.uniform(1 - j, 1 + j, size=(3, B)), rng.uniform(-1, 1, size=(1, B))])
        return self.apply_colour(x, f.astype(np.float32))

    def apply_colour(self, x: torch.Tensor, factors: np.ndarray) -> torch.Tensor:
        """(B, 3, H, W) float RGB in [0, 1] -> jittered, clamped to [0, 1]; ``factors`` (4, B) are the
        brightness, contrast and saturation factors and the hue draw in [-1, 1] (``AugmentDraw.colour``).

        Brightness ``x f_b``, contrast ``(x - m) f_c + m`` (m = the image's mean luma), saturation
        ``(x - luma) f_s + luma`` and the hue rotation are all linear, so they are applied as one per-image
        3x3 matrix and offset: ``A = f_c f_b Hue Sat``, ``b = (1 - f_c) m`` (Sat and Hue keep grey)."""
        B = x.shape[0]
        f_b, f_c, f_s, hue = torch.from_numpy(np.ascontiguousarray(factors, np.float32))
        theta = hue * (2 * np.pi * self.hue_turn)
        luma = _RGB2YIQ[0]  # (3,)
        sat = f_s[:, None, None] * torch.eye(3) + (1 - f_s)[:, None, None] * luma[None, None, :]  # (B, 3, 3)
        A = (f_c * f_b)[:, None, None] * hue_matrix(theta) @ sat  # (B, 3, 3)
        m = f_b * torch.einsum("c,bc->b", luma, x.mean(dim=(2, 3)))  # (B,) mean luma after brightness
        y = torch.bmm(A, x.reshape(B, 3, -1)) + ((1 - f_c) * m)[:, None, None]
        return y.reshape(x.shape).clamp_(0.0, 1.0)


_RGB2YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])


def hue_matrix(theta: torch.Tensor) -> torch.Tensor:
    """(B,) rad -> (B, 3, 3) RGB matrices rotating the chroma (I, Q) plane of YIQ by ``theta``, luma kept."""
    c, s = torch.cos(theta), torch.sin(theta)
    R = torch.zeros(len(theta), 3, 3)
    R[:, 0, 0], R[:, 1, 1], R[:, 1, 2], R[:, 2, 1], R[:, 2, 2] = 1.0, c, -s, s, c
    return torch.linalg.inv(_RGB2YIQ) @ R @ _RGB2YIQ
