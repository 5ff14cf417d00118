"""Writing .mp4 video with OpenCV: H.264 (``avc1``) when OpenCV's FFmpeg has an encoder for it, else VP9
in MP4 (plays in current browsers), else MPEG-4 part 2 (``mp4v``, which most browsers do not play)."""

from __future__ import annotations

import functools
import os
import tempfile
from pathlib import Path

import click
import numpy as np

#: Codecs tried in order: (fourcc, name, browsers play it).
CODECS = (
    ("avc1", "H.264", True),
    ("H264", "H.264", True),
    ("vp09", "VP9", True),
    ("mp4v", "MPEG-4 part 2", False),
)


@functools.lru_cache(maxsize=1)
def video_codec() -> tuple[str, str, bool]:
    """The first of ``CODECS`` that this OpenCV can write into an .mp4 (probed once, FFmpeg's log muted)."""
    import cv2

    with tempfile.TemporaryDirectory() as d:
        for fourcc, name, web in CODECS:
            path = str(Path(d) / f"probe-{fourcc}.mp4")
            with _muted_stderr():
                vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*fourcc), 25.0, (64, 48))
                ok = vw.isOpened()
                if ok:
                    vw.write(np.zeros((48, 64, 3), np.uint8))
                vw.release()
            if ok and os.path.getsize(path) > 0:
                return fourcc, name, web
    raise click.ClickException("OpenCV cannot write an .mp4 with any of " + ", ".join(c[0] for c in CODECS))


class _muted_stderr:
    """Redirect file descriptor 2 to /dev/null (FFmpeg logs failed encoder probes there)."""

    def __enter__(self):
        self.saved = os.dup(2)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 2)
        os.close(null)

    def __exit__(self, *exc):
        os.dup2(self.saved, 2)
        os.close(self.saved)
