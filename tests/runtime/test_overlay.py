"""The run video's overlay, driven by a fake ``Command`` stream (no simulator, no model)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lyrn_runtime.command import Command, Status
from lyrn_runtime.overlay import VideoOverlay, symlog, video_codec
from lyrn_runtime.run import VideoOverlay as RunVideoOverlay

FULL, CROP, GRID = (1280, 768), (340, 100, 600, 600), 8


def fake_stream(n: int = 40):
    """(frame, cmd, q, t) at 50 Hz: two clusters, V falling from 0.5 through 0 to -2e-4 at the end."""
    frame = np.full((230, 384, 3), 120, np.uint8)
    V = np.concatenate([np.geomspace(0.5, 1e-5, n - 10), np.full(10, -2e-4)])
    for k in range(n):
        cells = np.array([[2, 3], [2, 4], [5, 1]])
        cmd = Command(
            qd=np.full(6, 0.3 * (1 - k / n)),
            clf=float(V[k]),
            status=Status.TRACKING,
            n_cells=3,
            clusters=2,
            chosen=0,
            cluster_V=np.array([V[k], 0.8]),
            cells=cells,
            labels=np.array([0, 0, 1]),
        )
        yield frame, cmd, np.zeros(6), k * 0.02


def filled(overview: bool = True) -> VideoOverlay:
    def view(size):
        return np.full((size[1], size[0], 3), 200, np.uint8)

    ov = VideoOverlay(CROP, FULL, GRID, keep=2, overview=view if overview else None)
    for args in fake_stream():
        ov(*args)
    return ov


def test_frame_size_and_layout():
    ov = filled()
    idx = ov.frame_indices()
    assert len(idx) == 20  # every second call is a video frame (25 fps of a 50 Hz camera)
    f = ov.compose(idx[-1])
    assert f.shape[1] >= 960 and f.shape[0] % 2 == 0 and f.shape[1] % 2 == 0 and f.dtype == np.uint8
    assert all(ov.compose(i).shape == f.shape for i in idx)  # a fixed layout over the run
    assert RunVideoOverlay is VideoOverlay  # the run module's name stays valid for its callers


def test_negative_v_is_drawn_below_zero():
    ov = filled()
    last = ov.compose(ov.frame_indices()[-1])
    early = ov.compose(ov.frame_indices()[5])  # before V < 0
    red = (last[..., 2] > 200) & (last[..., 1] < 90) & (last[..., 0] < 90)
    red_early = (early[..., 2] > 200) & (early[..., 1] < 90) & (early[..., 0] < 90)
    assert red.sum() > red_early.sum() + 20  # the negative stretch is drawn, in its own colour
    assert symlog(-2e-4) < 0 < symlog(1e-6) and np.isclose(symlog(-0.3), -symlog(0.3))


def test_legend_and_views_are_drawn():
    ov = filled()
    i = ov.frame_indices()[3]
    s = ov.steps[i]
    legend = ov._legend(s)
    assert legend.std() > 5  # text and swatches on the plain strip
    bare = ov._legend(type(s)(**{**s.__dict__, "labels": np.zeros(0, np.int64), "cells": np.zeros((0, 2))}))
    assert not np.array_equal(legend, bare)  # the cluster swatches are part of it
    with_view, without = ov.compose(i), filled(overview=False).compose(i)
    assert not np.array_equal(with_view, without)


def test_time_axis_is_fixed():
    """The traces' time axis is the run's: the first frame already has the last frame's ticks."""
    ov = filled()
    a, b = ov._v_trace(0, 480), ov._v_trace(len(ov.steps) - 1, 480)
    h = ov.trace_h
    assert np.array_equal(a[h - 20 :, :], b[h - 20 :, :])  # tick labels under the plot box


def test_write_video_and_strip(tmp_path):
    ov = filled()
    path = tmp_path / "run.mp4"
    name = ov.write(path)
    assert name == video_codec()[1] and path.stat().st_size > 1000
    cap = cv2.VideoCapture(str(path))
    ok, f = cap.read()
    cap.release()
    assert ok and f.shape == ov.compose(ov.frame_indices()[0]).shape
    strip = ov.strip(4, columns=2)
    assert strip.shape[1] == 2 * f.shape[1] and strip.shape[0] == 2 * f.shape[0]


def test_bad_width():
    with pytest.raises(ValueError, match="960"):
        VideoOverlay(CROP, FULL, GRID, width=640)
