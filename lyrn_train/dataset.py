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
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from lyrn_runtime.errors import LyrnError
from lyrn_train.presets import Preset

SPLITS = {"train": 0, "val": 1}
IOC_FLOOR = 1e-3  # warped IoC below this is treated as empty
_ARRAYS = ("image", "q", "V", "u", "ioc", "owner", "JtQJ")

#: the documented shard arrays (docs/DESIGN.md): key -> (shape after the sample axis, allowed dtype kinds);
#: "I" is the input size, "S" the grid and "K" the shard's instance slots. ``image`` must be uint8.
SHARD_SPEC = {
    "image": (("I", "I", 3), "u"),
    "q": ((6,), "f"),
    "V": (("K",), "f"),
    "u": (("K", 6), "f"),
    "T_base_goal": (("K", 4, 4), "f"),
    "n_instances": ((), "iu"),
    "ioc": (("S", "S"), "f"),
    "owner": (("S", "S"), "i"),
    "JtQJ": ((6, 6), "f"),
    "followed": ((), "iu"),
    "scene_id": ((), "iu"),
    "split": ((), "iu"),
}
_SHARD_GLOB = "shard-*.npz"
_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError)


class DatasetError(LyrnError, ValueError):
    """A dataset folder is missing, incomplete, corrupt or does not match the preset (named in the
    message)."""


# ----------------------------------------------------------------------------- manifest
def read_manifest(folder: str | Path) -> dict:
    """The folder's manifest.json, checked against the shard files: valid JSON, ``complete``, the keys
    the loader needs, every listed shard present once, no unlisted ``shard-*.npz`` beside them, and
    ``counts.samples`` (when given) equal to the sum of the shards' ``n``. Shard contents are checked
    when ``LyrnDataset`` opens them."""
    folder = Path(folder)
    path = folder / "manifest.json"
    if not path.is_file():
        raise DatasetError(f"no manifest.json in {folder}")
    try:
        m = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path} is not valid JSON ({e})") from None
    if not isinstance(m, dict):
        raise DatasetError(f"{path} holds a {type(m).__name__}, not a JSON object")
    if not m.get("complete", False):
        raise DatasetError(f"dataset {folder} is incomplete (manifest 'complete' is not true)")
    absent = [k for k in ("input_size", "grid", "shards") if k not in m]
    if absent:
        raise DatasetError(f"{path} lacks the key(s) {absent}")
    _check_shard_list(folder, m)
    return m


def _check_shard_list(folder: Path, m: dict) -> None:
    path = folder / "manifest.json"
    shards = m["shards"]
    if not isinstance(shards, list) or not shards:
        raise DatasetError(f"{path}: 'shards' must be a non-empty list, got {shards!r:.80}")
    for i, sh in enumerate(shards):
        ok = isinstance(sh, dict) and isinstance(sh.get("name"), str) and Path(sh["name"]).name == sh["name"]
        if not ok or not isinstance(sh.get("n"), int) or sh["n"] < 0:
            raise DatasetError(
                f"{path}: shard entry {i} must be {{'name': file name, 'n': samples >= 0}}, got {sh!r:.120}"
            )
    names = [sh["name"] for sh in shards]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise DatasetError(f"{path} lists shard(s) more than once: {dup[:5]}")
    missing = [n for n in names if not (folder / n).is_file()]
    if missing:
        raise DatasetError(f"shards listed in {path} are missing: {missing[:5]}")
    unlisted = sorted({p.name for p in folder.glob(_SHARD_GLOB)} - set(names))
    if unlisted:
        raise DatasetError(
            f"{folder} holds shard file(s) that {path.name} does not list: {unlisted[:5]} "
            f"(a dataset written over another one, or a stale manifest)"
        )
    counts = m.get("counts") or {}
    total = sum(sh["n"] for sh in shards)
    if "samples" in counts and counts["samples"] != total:
        raise DatasetError(
            f"{path}: counts.samples is {counts['samples']} but its shards' 'n' add up to {total}"
        )
    if {"train", "val"} <= set(counts) and counts["train"] + counts["val"] != total:
        raise DatasetError(
            f"{path}: counts train {counts['train']} + val {counts['val']} != {total}, the samples its "
            f"shards list"
        )


# ----------------------------------------------------------------------------- shards
def shard_header(path: str | Path) -> dict[str, tuple[tuple, np.dtype]]:
    """``key -> (shape, dtype)`` of every array in the ``.npz`` shard at ``path``, read from the npy
    headers only (no array data is decompressed); a ``DatasetError`` names the shard when it is not a
    readable npz archive (truncated, another kind of file)."""
    path = Path(path)
    out = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for name in zf.namelist():
                if not name.endswith(".npy"):
                    continue
                with zf.open(name) as f:
                    fmt = np.lib.format
                    version = fmt.read_magic(f)
                    read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
                    shape, _fortran, dtype = read(f)
                out[name[: -len(".npy")]] = (tuple(shape), dtype)
    except _READ_ERRORS as e:
        raise DatasetError(
            f"shard {path} is not a readable .npz archive (truncated or not a shard file): "
            f"{type(e).__name__}: {e}"
        ) from None
    return out


def check_shard_header(path: Path, header: dict, n: int, input_size: int, grid: int) -> int:
    """Check a shard's arrays against ``SHARD_SPEC`` and the manifest (``n`` samples, input size, grid);
    returns its instance slots K. The message names the shard, the array and the problem."""
    missing = [k for k in SHARD_SPEC if k not in header]
    if missing:
        raise DatasetError(f"shard {path} lacks the array(s) {missing} (has {sorted(header)})")
    if len(header["V"][0]) != 2:
        raise DatasetError(f"shard {path}: V has shape {header['V'][0]}, expected (N, K)")
    K = header["V"][0][1]
    dims = {"I": input_size, "S": grid, "K": K}
    for key, (tail, kinds) in SHARD_SPEC.items():
        shape, dtype = header[key]
        want = (n,) + tuple(dims.get(d, d) for d in tail)
        if shape != want:
            what = "sample count" if shape[:1] != (n,) else "shape"
            raise DatasetError(
                f"shard {path}: {key} has shape {shape}, expected {want} ({what} disagrees: manifest n "
                f"{n}, input_size {input_size}, grid {grid}, K {K} from V)"
            )
        if dtype.kind not in kinds or (key == "image" and dtype != np.uint8):
            expected = "uint8" if key == "image" else {"f": "float", "i": "signed int", "iu": "int"}[kinds]
            raise DatasetError(f"shard {path}: {key} has dtype {dtype}, expected {expected}")
    return int(K)


def _read(z, path: Path, key: str, rows: np.ndarray | None = None) -> np.ndarray:
    """``z[key]`` (optionally ``[rows]``), with a read failure named by shard and array."""
    try:
        a = z[key]
    except _READ_ERRORS as e:
        raise DatasetError(
            f"shard {path}: array {key} cannot be read (truncated or corrupt): {type(e).__name__}: {e}"
        ) from None
    return a if rows is None else a[rows]


def check_shard_split(path: Path, split: np.ndarray, scene_id: np.ndarray, val_every: int | None) -> None:
    """``split`` holds only 0 (train) and 1 (val) and, when the manifest's config gives ``val_every``,
    follows the scene-level rule ``scene_id % val_every == val_every - 1 -> val``."""
    bad = np.flatnonzero((split != 0) & (split != 1))
    if bad.size:
        raise DatasetError(
            f"shard {path}: split must be 0 (train) or 1 (val); sample {bad[0]} has {split[bad[0]]}"
        )
    if val_every:
        want = (scene_id % val_every == val_every - 1).astype(split.dtype)
        bad = np.flatnonzero(split != want)
        if bad.size:
            i = bad[0]
            raise DatasetError(
                f"shard {path}: sample {i} (scene {scene_id[i]}) has split {split[i]}, but the manifest's "
                f"rule scene % {val_every} == {val_every - 1} -> val gives {want[i]}"
            )


def check_shard_values(path: Path, chunk: dict, rows: np.ndarray) -> None:
    """Values the loss relies on (``chunk`` holds the shard's ``rows``): q and JtQJ finite, ioc in
    [0, 1], owner in [-1, K), an owner for every cell with ioc > 0, and finite V and u for every instance
    that owns a cell. NaN is allowed only in unused instance slots (padding) and in instances that own
    no cell, as the format documents."""

    def fail(mask_rows: np.ndarray, problem: str):
        i = int(np.flatnonzero(mask_rows)[0])
        raise DatasetError(f"shard {path}: sample {int(rows[i])}: {problem}")

    for key in ("q", "JtQJ"):
        ok = np.isfinite(chunk[key]).reshape(len(rows), -1).all(1)
        if not ok.all():
            fail(~ok, f"{key} is NaN or infinite")
    ioc, owner, K = chunk["ioc"], chunk["owner"].astype(np.int64), chunk["V"].shape[1]
    ok = ((ioc >= 0) & (ioc <= 1 + 1e-6)).reshape(len(rows), -1).all(1)  # NaN fails both
    if not ok.all():
        fail(~ok, "ioc is outside [0, 1] or NaN")
    ok = ((owner >= -1) & (owner < K)).reshape(len(rows), -1).all(1)
    if not ok.all():
        fail(~ok, f"owner is outside [-1, {K - 1}] (K = {K} instance slots)")
    ok = ~((ioc > 0) & (owner < 0)).reshape(len(rows), -1).any(1)
    if not ok.all():
        fail(~ok, "a cell with ioc > 0 has owner -1 (every object cell needs an owning instance)")
    safe = np.clip(owner, 0, None)
    b = np.arange(len(rows))[:, None, None]
    used = owner >= 0
    V_own = np.where(used, chunk["V"][b, safe], 0.0)
    u_own = np.where(used[..., None], chunk["u"][b, safe], 0.0)
    ok = np.isfinite(V_own).reshape(len(rows), -1).all(1) & np.isfinite(u_own).reshape(len(rows), -1).all(1)
    if not ok.all():
        fail(~ok, "V or u is NaN or infinite for an instance that owns a cell (its label must be finite)")


def _check_split_totals(folder: Path, m: dict, n_split: list[int], n_scenes: list[int]) -> None:
    """The manifest's ``counts.train`` / ``counts.val`` (samples) equal the shards' split counts, and
    its ``split.train_scenes`` / ``split.val_scenes`` bound the scenes the shards hold (a scene whose
    every start pose failed has no sample)."""
    path = folder / "manifest.json"
    counts, rule = m.get("counts") or {}, m.get("split") or {}
    for name, c in SPLITS.items():
        if name in counts and counts[name] != n_split[c]:
            raise DatasetError(
                f"{path}: counts.{name} is {counts[name]} but the shards hold {n_split[c]} {name} samples"
            )
        want = rule.get(f"{name}_scenes") if isinstance(rule, dict) else None
        if isinstance(want, int) and n_scenes[c] > want:
            raise DatasetError(
                f"{path}: split.{name}_scenes is {want} but the shards hold samples of {n_scenes[c]} "
                f"{name} scenes"
            )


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
