"""Atomic file writes: a temporary file in the target's folder, fsync, then ``os.replace``.

A reader (or a crash) sees either the old file or the complete new one, never a half-written file.
Files are created with mode 0644 (``mkstemp`` makes them 0600). The one writer of the package: text
and bytes go through ``atomic_write_text`` / ``atomic_write_bytes``; writers that need a file name
(OpenCV's ``VideoWriter`` and ``imwrite``, ``torch.save``, ``np.savez``) write into ``atomic_path``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

FILE_MODE = 0o644


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on a clean exit it is fsynced, made 0644 and renamed
    onto ``path``; on an exception it is removed and ``path`` is left untouched.

    The temporary name ends in ``suffix`` (default: ``path``'s), so writers that pick the format from
    the extension (``cv2.imwrite``, ``cv2.VideoWriter``) behave as for ``path``. Missing parent folders
    are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ext = path.suffix if suffix is None else suffix
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{ext}")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (mode 0644)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (mode 0644)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_image(path: str | os.PathLike, image, params: tuple = ()) -> None:
    """``cv2.imwrite`` of ``image`` to ``path`` atomically (missing folders created); an ``OSError`` with a
    one-line reason when OpenCV cannot encode it (an unknown extension) or the file cannot be written."""
    import cv2  # only where an image is written: ``import lyrn_runtime`` stays cheap

    try:
        with atomic_path(path) as tmp:
            if not cv2.imwrite(str(tmp), image, list(params)):
                raise OSError("OpenCV cannot encode an image for this file name (use .png or .jpg)")
    except cv2.error as e:
        raise OSError((str(e).strip().splitlines() or [type(e).__name__])[-1]) from None

