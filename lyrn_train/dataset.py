"""In-memory dataset of ``lyrn datagen`` folders (format in docs/DESIGN.md) and its training batches.

Memory: images stay uint8 (N * S_in^2 * 3 bytes: 20,000 samples at 128 px = 0.98 GB; at 416 px 10.4 GB);
the other arrays add about 1.5 KB per sample at a 16x16 grid. Arrays are preallocated from the
manifest's counts, so loading peaks at the final size plus one shard.

The folder format is read and checked in ``dataset_format``, the augmentation of paper IV-C is
``augment``; their public names are importable from here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lyrn_train.augment import IOC_FLOOR, Augment, AugmentDraw, hue_matrix, random_affine, warp_ioc
from lyrn_train.dataset_format import (
    SHARD_SPEC,
    SPLITS,
    DatasetError,
    _check_split_totals,
    _read,
    check_shard_header,
    check_shard_split,
    check_shard_values,
    read_manifest,
    shard_header,
)
from lyrn_train.presets import Preset

_ARRAYS = ("image", "q", "V", "u", "ioc", "owner", "JtQJ")


class LyrnDataset:
    """All samples of one split in memory: ``image`` (N, S_in, S_in, 3) uint8 RGB, ``q`` (N, 6),
    ``V`` (N, K), ``u`` (N, K, 6), ``ioc`` (N, S, S), ``owner`` (N, S, S) int8, ``JtQJ`` (N, 6, 6).

    ``folder`` may be a sequence of dataset folders (e.g. the offline data and a ``lyrn dagger`` folder):
    their samples are concatenated in the given order; they must share the input size and grid, and K is
    the largest ``K_max`` among them (NaN-padded, like a scene with fewer mugs). ``manifest`` is the first
    folder's, ``manifests`` all of them.

    Every load is checked (a ``DatasetError`` names the file and the problem): the manifest against the
    shard files (``read_manifest``), each shard's array names, shapes, dtypes and sample count against the
    format and its manifest entry (npy headers, on open), its split against the manifest's counts and
    split rule, and the values of the loaded samples (``check_shard_values``)."""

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

    def _scan_folder(self, folder: Path, m: dict) -> list[tuple[Path, np.ndarray, int]]:
        """``(shard path, indices of this split's samples, K)`` per shard of one folder, after the header
        and split checks; the split's totals are checked against the manifest's counts and scenes."""
        code, val_every = SPLITS[self.split], (m.get("config") or {}).get("val_every")
        val_every = val_every if isinstance(val_every, int) and val_every > 0 else None
        out, n_split, scenes = [], [0, 0], [set(), set()]
        for sh in m["shards"]:
            path = folder / sh["name"]
            K = check_shard_header(path, shard_header(path), sh["n"], self.input_size, self.grid)
            with np.load(path, allow_pickle=False) as z:
                s, scene = _read(z, path, "split"), _read(z, path, "scene_id")
            check_shard_split(path, s, scene, val_every)
            for c in (0, 1):
                n_split[c] += int((s == c).sum())
                scenes[c].update(np.unique(scene[s == c]).tolist())
            out.append((path, np.flatnonzero(s == code), K))
        _check_split_totals(folder, m, n_split, [len(x) for x in scenes])
        return out

    def _load(self, max_samples: int | None) -> dict:
        """Two passes: check every shard's header and split, counting this split's samples per shard (reads
        only ``split`` and ``scene_id``), then fill preallocated arrays shard by shard, checking the
        values (peak memory = final size + one shard)."""
        pairs = zip(self.folders, self.manifests, strict=True)
        scans = [s for f, m in pairs for s in self._scan_folder(f, m)]
        keeps, total, K = [], 0, max(k for _p, _keep, k in scans)
        for _path, keep, _k in scans:
            if max_samples is not None:
                keep = keep[: max(0, max_samples - total)]
            keeps.append(keep)
            total += keep.size
        if total == 0:
            names = ", ".join(str(f) for f in self.folders)
            raise DatasetError(f"dataset {names} has no {self.split!r} samples")
        out, filled = None, 0
        for (path, _all, _k), keep in zip(scans, keeps, strict=True):
            if keep.size == 0:
                continue
            with np.load(path, allow_pickle=False) as z:
                chunk = {k: _read(z, path, k, keep) for k in _ARRAYS}
            check_shard_values(path, chunk, keep)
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
        draw: AugmentDraw | None = None,
    ) -> dict:
        """Tensors for samples ``idx``: ``image`` (B, 3, S_in, S_in) float in [0, 1], ``q`` (B, 6),
        ``ioc`` (B, S, S), ``V_cell`` (B, S, S), ``u_cell`` (B, S, S, 6), ``JtQJ`` (B, 6, 6). With
        ``augment``, the per-sample transforms are ``draw`` (one row per sample of ``idx``), else drawn
        from ``rng``."""
        a = {k: v[idx] for k, v in self.arrays.items()}
        image, ioc, owner = a["image"], a["ioc"], a["owner"]
        if augment is not None:
            draw = augment.draw(rng, len(idx), image.shape[1]) if draw is None else draw
            image, ioc, owner = augment.apply_geometry(image, ioc, owner, draw.affine)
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
            t["image"] = augment.apply_colour(t["image"], draw.colour)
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


__all__ = [
    "IOC_FLOOR",
    "SHARD_SPEC",
    "SPLITS",
    "Augment",
    "AugmentDraw",
    "DatasetError",
    "LyrnDataset",
    "cell_targets",
    "check_shard_header",
    "check_shard_split",
    "check_shard_values",
    "hue_matrix",
    "random_affine",
    "read_manifest",
    "shard_header",
    "warp_ioc",
]
