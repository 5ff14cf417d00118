"""In-memory dataset of a ``lyrn datagen`` folder (format in docs/DESIGN.md) and the augmentation of
paper IV-C.

Memory: images stay uint8 (N * S_in^2 * 3 bytes: 20,000 samples at 128 px = 0.98 GB; at 416 px 10.4 GB);
the other arrays add about 1.5 KB per sample at a 16x16 grid. Arrays are preallocated from the
manifest's counts, so loading peaks at the final size plus one shard.

Augmentation (``Augment``, seeded by a numpy Generator, applied per batch):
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

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from lyrn_runtime.errors import LyrnError
from lyrn_train.presets import Preset

SPLITS = {"train": 0, "val": 1}
IOC_FLOOR = 1e-3  # warped IoC below this is treated as empty
_ARRAYS = ("image", "q", "V", "u", "ioc", "owner", "JtQJ")


class DatasetError(LyrnError, ValueError):
    """A dataset folder is missing, incomplete or does not match the preset (named in the message)."""


def read_manifest(folder: str | Path) -> dict:
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        raise DatasetError(f"no manifest.json in {folder}")
    m = json.loads(path.read_text())
    if not m.get("complete", False):
        raise DatasetError(f"dataset {folder} is incomplete (manifest 'complete' is not true)")
    return m


class LyrnDataset:
    """All samples of one split in memory: ``image`` (N, S_in, S_in, 3) uint8 RGB, ``q`` (N, 6),
    ``V`` (N, K), ``u`` (N, K, 6), ``ioc`` (N, S, S), ``owner`` (N, S, S) int8, ``JtQJ`` (N, 6, 6).

    ``folder`` may be a sequence of dataset folders (e.g. the offline data and a ``lyrn dagger`` folder):
    their samples are concatenated in the given order; they must share the input size and grid, and K is
    the largest ``K_max`` among them (NaN-padded, like a scene with fewer mugs). ``manifest`` is the first
    folder's, ``manifests`` all of them."""

    def __init__(
        self,
        folder: str | Path | list | tuple,
        split: str = "train",
        preset: Preset | None = None,
        max_samples: int | None = None,
    ):
        if split not in SPLITS:
            raise DatasetError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
        folders = [folder] if isinstance(folder, (str, Path)) else list(folder)
        if not folders:
            raise DatasetError("no dataset folder given")
        self.folders, self.split = [Path(f) for f in folders], split
        self.folder = self.folders[0]
        self.manifests = [read_manifest(f) for f in self.folders]
        self.manifest = self.manifests[0]
        self.input_size, self.grid = int(self.manifest["input_size"]), int(self.manifest["grid"])
        for f, m in zip(self.folders, self.manifests, strict=True):
            if (int(m["input_size"]), int(m["grid"])) != (self.input_size, self.grid):
                raise DatasetError(
                    f"dataset {f} has input_size {m['input_size']}, grid {m['grid']}; {self.folder} has "
                    f"{self.input_size}, {self.grid}: datasets for one model must share both"
                )
        if preset is not None and (preset.input_size, preset.grid) != (self.input_size, self.grid):
            raise DatasetError(
                f"dataset {self.folder} has input_size {self.input_size}, grid {self.grid}; "
                f"preset {preset.name!r} needs {preset.input_size}, {preset.grid}"
            )
        self.arrays = self._load(max_samples)

    def _load(self, max_samples: int | None) -> dict:
        """Two passes: count this split's samples per shard (reads only ``split``), then fill
        preallocated arrays shard by shard (peak memory = final size + one shard)."""
        code = SPLITS[self.split]
        pairs = zip(self.folders, self.manifests, strict=True)
        shards = [f / sh["name"] for f, m in pairs for sh in m["shards"]]
        missing = [str(p) for p in shards if not p.is_file()]
        if missing:
            raise DatasetError(f"shards listed in manifest.json are missing: {missing[:5]}")
        keeps, total, K = [], 0, 0
        for path in shards:
            with np.load(path, allow_pickle=False) as z:
                keep = np.flatnonzero(z["split"] == code)
                K = max(K, int(z["V"].shape[1]))
            if max_samples is not None:
                keep = keep[: max(0, max_samples - total)]
            keeps.append(keep)
            total += keep.size
        if total == 0:
            names = ", ".join(str(f) for f in self.folders)
            raise DatasetError(f"dataset {names} has no {self.split!r} samples")
        out, filled = None, 0
        for path, keep in zip(shards, keeps, strict=True):
            if keep.size == 0:
                continue
            with np.load(path, allow_pickle=False) as z:
                chunk = {k: z[k][keep] for k in _ARRAYS}
            if out is None:
                out = {k: np.empty((total,) + v.shape[1:], v.dtype) for k, v in chunk.items()}
                out["V"] = np.full((total, K), np.nan, np.float32)
                out["u"] = np.full((total, K, 6), np.nan, np.float32)
            for k, v in chunk.items():
                if k in ("V", "u"):
                    out[k][filled : filled + keep.size, : v.shape[1]] = v
                else:
                    out[k][filled : filled + keep.size] = v
            filled += keep.size
        return out

    def __len__(self) -> int:
        return len(self.arrays["q"])

    def batch(
        self,
        idx: np.ndarray,
        augment: Augment | None = None,
        rng: np.random.Generator | None = None,
        device: str | torch.device = "cpu",
    ) -> dict:
        """Tensors for samples ``idx``: ``image`` (B, 3, S_in, S_in) float in [0, 1], ``q`` (B, 6),
        ``ioc`` (B, S, S), ``V_cell`` (B, S, S), ``u_cell`` (B, S, S, 6), ``JtQJ`` (B, 6, 6)."""
        a = {k: v[idx] for k, v in self.arrays.items()}
        image, ioc, owner = a["image"], a["ioc"], a["owner"]
        if augment is not None:
            image, ioc, owner = augment.geometry(image, ioc, owner, rng)
        V_cell, u_cell = cell_targets(a["V"], a["u"], owner)
        t = {
            "image": torch.from_numpy(np.ascontiguousarray(image)).permute(0, 3, 1, 2).float().div_(255.0),
            "q": torch.from_numpy(a["q"].astype(np.float32)),
            "ioc": torch.from_numpy(ioc.astype(np.float32)),
            "V_cell": torch.from_numpy(V_cell),
            "u_cell": torch.from_numpy(u_cell),
            "JtQJ": torch.from_numpy(a["JtQJ"].astype(np.float32)),
        }
        if augment is not None:
            t["image"] = augment.colour(t["image"], rng)
        return {k: v.to(device) for k, v in t.items()}


def cell_targets(V: np.ndarray, u: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, K), (B, K, 6), owner (B, S, S) -> V_cell (B, S, S), u_cell (B, S, S, 6) float32; zero where
    the owner is -1 (or its label is NaN padding)."""
    B = owner.shape[0]
    own = owner.astype(np.int64)
    safe = np.clip(own, 0, None)
    b = np.arange(B)[:, None, None]
    V_cell = np.where(own >= 0, V[b, safe], 0.0)
    u_cell = np.where((own >= 0)[..., None], u[b, safe], 0.0)
    return np.nan_to_num(V_cell).astype(np.float32), np.nan_to_num(u_cell).astype(np.float32)


# ----------------------------------------------------------------------------- augmentation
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


class Augment:
    """Paper IV-C augmentation; bounds are the paper's (see module doc)."""

    def __init__(self, scale=(0.95, 1.05), max_deg: float = 1.5, jitter: float = 0.1, hue_turn: float = 0.05):
        if not (0 < scale[0] <= 1 <= scale[1]):
            raise ValueError(f"scale range must contain 1 and be positive, got {scale}")
        if max_deg < 0 or not (0 <= jitter < 1) or not (0 <= hue_turn <= 0.5):
            raise ValueError(
                f"need max_deg >= 0, 0 <= jitter < 1, 0 <= hue_turn <= 0.5; got "
                f"{max_deg}, {jitter}, {hue_turn}"
            )
        self.scale, self.max_deg, self.jitter, self.hue_turn = scale, max_deg, jitter, hue_turn

    def geometry(self, image: np.ndarray, ioc: np.ndarray, owner: np.ndarray, rng: np.random.Generator):
        """(B, S_in, S_in, 3) uint8, (B, S, S), (B, S, S) -> warped copies."""
        size = image.shape[1]
        img, io, ow = np.empty_like(image), np.empty_like(ioc), np.empty_like(owner)
        for b in range(image.shape[0]):
            M = random_affine(rng, size, self.scale, self.max_deg)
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
        """(B, 3, H, W) float RGB in [0, 1] -> jittered, clamped to [0, 1].

        Brightness ``x f_b``, contrast ``(x - m) f_c + m`` (m = the image's mean luma), saturation
        ``(x - luma) f_s + luma`` and the hue rotation are all linear, so they are applied as one per-image
        3x3 matrix and offset: ``A = f_c f_b Hue Sat``, ``b = (1 - f_c) m`` (Sat and Hue keep grey)."""
        B, j = x.shape[0], self.jitter
        f_b, f_c, f_s = torch.from_numpy(rng.uniform(1 - j, 1 + j, size=(3, B)).astype(np.float32))
        theta = torch.from_numpy(rng.uniform(-1, 1, size=B).astype(np.float32)) * (2 * np.pi * self.hue_turn)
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
