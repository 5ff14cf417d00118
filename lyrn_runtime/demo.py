"""``python -m lyrn_runtime.demo`` (``make demo``): one simulated grasp with the shipped model, or the oracle.

Uses ``lyrn_runtime.models.path()`` when it exists, else says so and runs ``--oracle``; writes the annotated
video ``out/demo.mp4`` (``lyrn_runtime.overlay``), the run's summary ``out/demo.json`` and a picture of
four of the video's frames ``out/demo.png``, and prints the one-line summary and where the files are.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from lyrn_runtime import models

MODEL = models.folder() / f"{models.DEFAULT_MODEL}.onnx"  # the shipped model, installed with lyrn
OUT = Path("out")
VIDEO, JSON, PICTURE = OUT / "demo.mp4", OUT / "demo.json", OUT / "demo.png"


def video_strip(video: str | Path, n: int = 4, columns: int = 2, width: int | None = None) -> np.ndarray:
    """``n`` frames spread evenly over ``video`` (the last one included), tiled ``columns`` wide; the tiles
    are shrunk to ``width`` px when given."""
    import cv2

    cap = cv2.VideoCapture(str(video))
    frames = []
    ok, f = cap.read()
    while ok:
        frames.append(f)
        ok, f = cap.read()
    cap.release()
    if not frames:
        raise OSError(f"cannot read frames from {video}")
    tiles = [frames[int(round(k))] for k in np.linspace(0, len(frames) - 1, n)]
    if width is not None:
        h = round(tiles[0].shape[0] * width / tiles[0].shape[1])
        tiles = [cv2.resize(t, (width, h), interpolation=cv2.INTER_AREA) for t in tiles]
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    return np.vstack([np.hstack(tiles[r : r + columns]) for r in range(0, len(tiles), columns)])


def describe_video(path: Path) -> str:
    """``"960x532 px, VP9 (vp09), 131 frames at 25 fps"`` of an mp4 written here."""
    import cv2

    from lyrn_runtime.video import video_codec

    cap = cv2.VideoCapture(str(path))
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    n, fps = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    fourcc, name, _ = video_codec()
    return f"{w}x{h} px, {name} ({fourcc}), {n} frames at {fps:g} fps"


def main(argv: list[str] | None = None) -> int:
    import cv2

    from lyrn_runtime.run import run_cmd

    args = ["--sim", "--mugs", "3", "--seed", "0", "--video", str(VIDEO), "--json", str(JSON)]
    if MODEL.exists():
        args += ["--model", str(MODEL)]
    else:
        print(f"{MODEL} not found (no trained model shipped yet): running the ground-truth --oracle instead")
        args += ["--oracle"]
    OUT.mkdir(exist_ok=True)
    t0 = time.monotonic()
    rc = run_cmd.main(args + list(argv or []), standalone_mode=False) or 0
    if VIDEO.exists():
        cv2.imwrite(str(PICTURE), video_strip(VIDEO))
        print(f"video:   {VIDEO} ({describe_video(VIDEO)})")
        print(f"picture: {PICTURE} (4 frames of the video)")
    print(f"summary: {JSON} (wall clock {time.monotonic() - t0:.0f} s)")
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
