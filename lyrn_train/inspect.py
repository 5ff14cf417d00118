"""Pictures of dataset samples: the network image with the grid, IoC shading, the owner of each cell
and each instance's V and |u|."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from lyrn_runtime.model_meta import IOC_THRESHOLD

PALETTE = [(66, 135, 245), (245, 96, 66), (80, 200, 120), (230, 200, 40), (180, 80, 220)]  # BGR
LOOKALIKE_BGR = (255, 0, 255)
OCCLUDER_BGR = (0, 255, 255)


def _rows(s: dict, key: str) -> np.ndarray:
    """The rows of a NaN-padded per-sample record (none when the dataset lacks it)."""
    a = np.asarray(s.get(key, np.zeros((0, 4))), float).reshape(-1, 4)
    return a[np.isfinite(a).all(axis=1)]


def load_sample(data: str | Path, index: int) -> dict:
    data = Path(data)
    manifest = json.loads((data / "manifest.json").read_text())
    for sh in manifest["shards"]:
        if index < sh["n"]:
            with np.load(data / sh["name"], allow_pickle=False) as z:
                s = {k: z[k][index] for k in z.files}
            s["grid"] = manifest["grid"]
            s["profile"] = (manifest.get("config") or {}).get("profile", "default")
            return s
        index -= sh["n"]
    raise IndexError(f"sample index out of range: the dataset has {manifest['counts']['samples']} samples")


def render_sample(s: dict, scale: int = 4) -> np.ndarray:
    """BGR picture (H*scale, W*scale + panel, 3)."""
    img = cv2.cvtColor(s["image"], cv2.COLOR_RGB2BGR)
    S_in, G = img.shape[0], int(s["grid"])
    big = cv2.resize(img, (S_in * scale, S_in * scale), interpolation=cv2.INTER_NEAREST)
    cs = S_in * scale / G
    overlay = big.copy()
    for r in range(G):
        for c in range(G):
            k = int(s["owner"][r, c])
            if k < 0:
                continue
            p0 = (int(c * cs), int(r * cs))
            p1 = (int((c + 1) * cs), int((r + 1) * cs))
            col = PALETTE[k % len(PALETTE)]
            a = float(s["ioc"][r, c])
            cv2.rectangle(overlay, p0, p1, tuple(int(a * v) for v in col), -1)
    big = cv2.addWeighted(overlay, 0.5, big, 0.5, 0)
    for i in range(G + 1):
        x = int(i * cs)
        cv2.line(big, (x, 0), (x, S_in * scale), (200, 200, 200), 1)
        cv2.line(big, (0, x), (S_in * scale, x), (200, 200, 200), 1)
    for box in _rows(s, "occluder") * S_in:  # the occluder (fractions of the image)
        p0, p1 = tuple(int(v * scale) for v in box[:2]), tuple(int(v * scale) - 1 for v in box[2:])
        cv2.rectangle(big, p0, p1, OCCLUDER_BGR, 2)
    for box in _rows(s, "lookalike_box"):  # look-alikes: outlined, never owners
        p0, p1 = tuple(int(v * scale) for v in box[:2]), tuple(int(v * scale) - 1 for v in box[2:])
        cv2.rectangle(big, p0, p1, LOOKALIKE_BGR, 1)
    for r in range(G):
        for c in range(G):
            if s["ioc"][r, c] > IOC_THRESHOLD:
                cv2.circle(big, (int((c + 0.5) * cs), int((r + 0.5) * cs)), 3, (255, 255, 255), -1)
    panel = np.full((big.shape[0], 260, 3), 30, np.uint8)
    grey = (230, 230, 230)
    q = np.round(np.asarray(s["q"], float), 2).tolist()
    lines = [(f"q[0:3] = {q[:3]} rad", grey), (f"q[3:6] = {q[3:]} rad", grey),
             (f"followed: {int(s['followed'])}", grey), (f"dots: IoC > {IOC_THRESHOLD:g}", grey), ("", grey)]
    for k in range(int(s["n_instances"])):
        V, u = float(s["V"][k]), np.abs(s["u"][k]).max()
        lines.append((f"mug {k}: V={V:.4f}  |u|max={u:.3f} rad/s", PALETTE[k % len(PALETTE)]))
    if s.get("profile", "default") != "default":
        lines.append((f"profile: {s['profile']}", grey))
    if int(s["n_instances"]) == 0:
        lines.append(("no mug: every IoC 0, no owner, no V/u", grey))
    if "camera_error" in s:
        deg, m = (float(v) for v in s["camera_error"])
        lines.append((f"rendering camera: {deg:.2f} deg, {100 * m:.1f} cm off", grey))
    if "occluder" in s:
        occ = _rows(s, "occluder")
        text = "none" if not len(occ) else f"{100 * (occ[0, 2] - occ[0, 0]) * (occ[0, 3] - occ[0, 1]):.0f} %"
        lines.append((f"occluder (outlined): {text}", OCCLUDER_BGR))
    if "sensor" in s:
        blur, noise, jpeg = (float(v) for v in s["sensor"])
        lines.append((f"blur {blur:.2f} px, noise {noise:.1f}, JPEG {jpeg:.0f} (0: off)", grey))
    if "lookalike_box" in s:
        n = len(_rows(s, "lookalike_box"))
        lines.append((f"look-alikes (outlined, never targets): {n}", LOOKALIKE_BGR))
    for i, (t, col) in enumerate(lines):
        cv2.putText(panel, t, (8, 22 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42, col, 1, cv2.LINE_AA)
    return np.concatenate([big, panel], 1)
