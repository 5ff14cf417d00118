"""A ``lyrn datagen`` folder read and checked against its format (docs/DESIGN.md): ``manifest.json``
against the shard files it lists, each shard's arrays against ``SHARD_SPEC`` (npy headers only), its split
against the manifest's counts and rule, and the values the loss relies on. A ``DatasetError`` names the
file, the array and the problem. No torch here: tools that only read the format stay light."""

from __future__ import annotations

import json
import zipfile
import zlib
from pathlib import Path

import numpy as np

from lyrn_runtime.errors import LyrnError

SPLITS = {"train": 0, "val": 1}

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
