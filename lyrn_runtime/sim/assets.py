"""Files the simulator writes once and reuses: URDF and OBJ text and procedural textures, in a cache
folder (``LYRN_SIM_CACHE``, default ``lyrn_sim_<uid>`` in the temporary folder). Each file is written to a
temporary name and renamed, so concurrent scenes (data generation workers) share the folder."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np


def _cache_dir() -> Path:
    d = Path(os.environ.get("LYRN_SIM_CACHE", Path(tempfile.gettempdir()) / f"lyrn_sim_{os.getuid()}"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _write_once(name: str, text: str, suffix: str = ".urdf") -> Path:
    """Write ``text`` to a content-addressed file in the cache folder (atomic) and return its path."""
    path = _cache_dir() / f"{name}_{hashlib.sha1(text.encode()).hexdigest()[:12]}{suffix}"
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return path


def _make_textures(n: int = 8) -> list[Path]:
    """Procedural table textures (wood-like stripes, checkers, noise), written once to the cache."""
    import cv2

    rng = np.random.default_rng(1234)
    out = []
    for i in range(n):
        path = _cache_dir() / f"table_tex_{i}.png"
        out.append(path)
        if path.exists():
            continue
        yy, xx = np.mgrid[0:256, 0:256] / 256.0
        base = rng.uniform(60, 220, 3)
        if i % 3 == 0:  # stripes
            f = rng.uniform(8, 40)
            v = 0.5 + 0.5 * np.sin(2 * np.pi * f * (yy + 0.05 * np.sin(2 * np.pi * 3 * xx)))
        elif i % 3 == 1:  # checkers
            k = int(rng.integers(4, 16))
            v = ((np.floor(xx * k) + np.floor(yy * k)) % 2).astype(float)
        else:  # blotchy noise
            v = cv2.resize(rng.uniform(0, 1, (8, 8)), (256, 256), interpolation=cv2.INTER_CUBIC)
        img = base[None, None, :] * (0.75 + 0.25 * v[..., None]) + rng.normal(0, 6, (256, 256, 3))
        tmp = path.with_suffix(f".{os.getpid()}.tmp.png")
        cv2.imwrite(str(tmp), np.clip(img, 0, 255).astype(np.uint8))
        os.replace(tmp, path)
    return out


def _make_noise_textures(n: int = 12) -> list[Path]:
    """Procedural noise textures (fractal value noise between two colours, in places speckled or
    banded), content-addressed in the cache folder."""
    import cv2

    rng = np.random.default_rng(4321)
    out = []
    for i in range(n):
        v = np.zeros((256, 256))
        for octave, res in enumerate((4, 8, 16, 32, 64)):
            grid = rng.uniform(0, 1, (res, res))
            v += 0.55**octave * cv2.resize(grid, (256, 256), interpolation=cv2.INTER_CUBIC)
        v = (v - v.min()) / max(v.max() - v.min(), 1e-9)
        if i % 3 == 1:  # banded (marble-like)
            v = 0.5 + 0.5 * np.sin(2 * np.pi * (rng.uniform(2, 8) * v + rng.uniform(0, 1)))
        a, b = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
        img = a[None, None, :] + (b - a)[None, None, :] * v[..., None]
        if i % 3 == 2:  # speckle
            img += rng.normal(0, 25, (256, 256, 1))
        ok, buf = cv2.imencode(".png", np.clip(img, 0, 255).astype(np.uint8))
        path = _cache_dir() / f"noise_tex_{hashlib.sha1(buf.tobytes()).hexdigest()[:12]}.png"
        if not path.exists():
            tmp = path.with_suffix(f".{os.getpid()}.tmp.png")
            tmp.write_bytes(buf.tobytes())
            os.replace(tmp, path)
        out.append(path)
    return out
