"""The capture folder: what a capture writes and ``lyrn calibrate --from-dir DIR`` re-solves.

A capture folder holds ``capture.json`` (board config, image size, crop, the measured board-offset
guess, the source and, in the simulator, the truth) and per view ``view_NNN.png`` + ``view_NNN.json``
(``kind`` = ``flange`` or ``table``, ``q`` in rad). ``load_capture_dir`` + ``detect_views`` re-solve
it offline.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calibration.board import BoardConfig, BoardDetector
from calibration.views import FLANGE, TABLE, View
from lyrn_runtime.atomic import atomic_write_text


@dataclass
class CaptureMeta:
    board: BoardConfig
    image_size: tuple
    crop: tuple | None = None
    T_flange_board_guess: list | None = None
    source: str = ""
    truth: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "board": self.board.to_dict(),
            "image_size": list(self.image_size),
            "crop": list(self.crop) if self.crop else None,
            "T_flange_board_guess": self.T_flange_board_guess,
            "source": self.source,
            "truth": self.truth,
        }

    @classmethod
    def from_dict(cls, d: dict) -> CaptureMeta:
        return cls(
            BoardConfig.from_dict(d["board"]),
            tuple(d["image_size"]),
            tuple(d["crop"]) if d.get("crop") else None,
            d.get("T_flange_board_guess"),
            d.get("source", ""),
            d.get("truth", {}),
        )


class CaptureWriter:
    """Writes ``capture.json`` and one image + JSON per view into ``folder``."""

    def __init__(self, folder: str | Path, meta: CaptureMeta):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.meta = meta
        self.n = 0
        atomic_write_text(self.folder / "capture.json", json.dumps(meta.to_dict(), indent=2) + "\n")

    def add(self, image: np.ndarray, kind: str, q: np.ndarray | None, extra: dict | None = None) -> str:
        name = f"view_{self.n:03d}"
        self.n += 1
        if not cv2.imwrite(str(self.folder / f"{name}.png"), image):
            raise OSError(f"cannot write {self.folder / name}.png")
        rec = {
            "kind": kind,
            "image": f"{name}.png",
            "q": None if q is None else [float(v) for v in q],
            **(extra or {}),
        }
        atomic_write_text(self.folder / f"{name}.json", json.dumps(rec, indent=2) + "\n")
        return name


def load_capture_dir(folder: str | Path) -> tuple[CaptureMeta, list[dict]]:
    """``capture.json`` and the per-view records (each with ``name`` and ``path`` added), sorted."""
    folder = Path(folder)
    meta_path = folder / "capture.json"
    if not meta_path.exists():
        raise FileNotFoundError(f"{meta_path} not found: not a capture folder")
    meta = CaptureMeta.from_dict(json.loads(meta_path.read_text()))
    recs = []
    for p in sorted(folder.glob("view_*.json")):
        r = json.loads(p.read_text())
        if r.get("kind") not in (FLANGE, TABLE):
            raise ValueError(f"{p}: 'kind' must be '{FLANGE}' or '{TABLE}', got {r.get('kind')!r}")
        if r["kind"] == FLANGE and (not isinstance(r.get("q"), list) or len(r["q"]) != 6):
            raise ValueError(f"{p}: a flange view needs 'q' with 6 joint angles (rad)")
        recs.append({**r, "name": p.stem, "path": str(folder / r.get("image", p.stem + ".png"))})
    return meta, recs


def detect_views(meta: CaptureMeta, records: Iterable[dict], progress=None) -> list[View]:
    det = BoardDetector(meta.board)
    views = []
    for r in progress(list(records)) if progress else records:
        img = cv2.imread(r["path"], cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"cannot read image {r['path']}")
        views.append(View(r["name"], r["kind"], det.detect(img), r.get("q")))
    return views
