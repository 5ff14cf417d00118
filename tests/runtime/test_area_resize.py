"""The integer-factor area resize (lyrn_runtime._area) against OpenCV's resize + BGR->RGB, byte for byte."""

import os

import cv2
import numpy as np
import pytest

from lyrn_runtime import preprocess as P
from lyrn_runtime.preprocess import CropResize, area_lut, preprocess

needs_c = pytest.mark.skipif(P.AREA_BACKEND != "c", reason="lyrn_runtime._area not built")


def _opencv(frame, cr):
    x0, y0, w, h = cr.crop_at_scale(frame.shape[1], frame.shape[0])
    out = cv2.resize(frame[y0 : y0 + h, x0 : x0 + w], (cr.input_size,) * 2, interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(out, cv2.COLOR_BGR2RGB)


def test_c_backend_is_built():
    """The C loop is what ships; a machine without a C compiler falls back to OpenCV (set
    LYRN_ALLOW_OPENCV_AREA=1 there to accept that)."""
    if os.environ.get("LYRN_ALLOW_OPENCV_AREA") == "1":
        pytest.skip("OpenCV fallback accepted by LYRN_ALLOW_OPENCV_AREA=1")
    assert P.AREA_BACKEND == "c", "lyrn_runtime._area is not built: pip install -e . with a C compiler"


@pytest.mark.parametrize("kx", range(1, 9))
@pytest.mark.parametrize("ky", range(1, 9))
def test_lut_is_opencv_rounding(kx, ky):
    """The table's mean of every block sum is OpenCV's: uniform blocks of value v give v, and random
    blocks (every rounding tie among them for the small factors) give cv2.resize's bytes."""
    S = 24
    rng = np.random.default_rng(kx * 10 + ky)
    img = rng.integers(0, 256, (S * ky, S * kx, 3), dtype=np.uint8)
    ref = cv2.resize(img, (S, S), interpolation=cv2.INTER_AREA)
    sums = img.reshape(S, ky, S, kx, 3).astype(np.int64).sum((1, 3))
    lut = np.frombuffer(area_lut(kx, ky), np.uint8)
    assert lut.shape == (255 * kx * ky + 1,)
    np.testing.assert_array_equal(lut[sums], ref)
    np.testing.assert_array_equal(lut[np.arange(256) * kx * ky], np.arange(256))


@needs_c
@pytest.mark.parametrize("k", [(1, 1), (2, 2), (3, 3), (6, 6), (2, 3), (5, 1), (4, 7), (8, 8)])
def test_c_resize_matches_opencv(k):
    """Random and structured frames, crops off the frame's origin, for square and unequal factors."""
    kx, ky = k
    S = 32
    rng = np.random.default_rng(kx * 100 + ky)
    W, H = S * kx + 37, S * ky + 11
    cr = CropResize((29, 5, S * kx, S * ky), (W, H), S)
    frames = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
              np.full((H, W, 3), 255, np.uint8),
              np.zeros((H, W, 3), np.uint8),
              (np.indices((H, W)).sum(0)[..., None] * np.array([1, 7, 13]) % 256).astype(np.uint8)]
    for f in frames:
        got = preprocess(f, cr)
        assert got.dtype == np.uint8 and got.shape == (S, S, 3) and got.flags.c_contiguous
        np.testing.assert_array_equal(got, _opencv(f, cr))


@needs_c
def test_c_resize_on_camera_frames():
    """The real camera's geometry (768 px crop of 1280 x 768 to 128 px, 6 x 6) on simulator frames and on
    the crop at a half-scale frame (3 x 3)."""
    from lyrn_runtime.bench import sim_frames

    cr = CropResize((256, 0, 768, 768), (1280, 768), 128)
    frames, _ = sim_frames(1.0, n=2)
    for f in frames:
        assert P._area_factors(768, 768, 128) == (6, 6)
        np.testing.assert_array_equal(preprocess(f, cr), _opencv(f, cr))
        half = np.ascontiguousarray(f[::2, ::2])
        np.testing.assert_array_equal(preprocess(half, cr), _opencv(half, cr))


def test_other_crops_go_through_opencv():
    """A crop that is no integer multiple of the input, and a frame that is not C-contiguous, give
    OpenCV's bytes too (OpenCV computes them)."""
    rng = np.random.default_rng(3)
    f = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    cr = CropResize((80, 0, 480, 480), (640, 480), 128)  # 3.75 x
    assert P._area_factors(480, 480, 128) is None
    np.testing.assert_array_equal(preprocess(f, cr), _opencv(f, cr))
    g = np.ascontiguousarray(rng.integers(0, 256, (768, 1280 * 2, 3), dtype=np.uint8))[:, ::2]
    cr6 = CropResize((256, 0, 768, 768), (1280, 768), 128)
    assert not g.flags.c_contiguous
    np.testing.assert_array_equal(preprocess(g, cr6), _opencv(g, cr6))


@needs_c
def test_c_resize_rejects_bad_buffers():
    f = np.zeros((64, 64, 3), np.uint8)
    out = np.empty((16, 16, 3), np.uint8)
    lut = area_lut(4, 4)
    with pytest.raises(ValueError, match="inside the frame"):
        P._area_c.area_rgb(f, out, 64, 64, 16, 1, 0, 4, 4, lut)
    with pytest.raises(ValueError, match="H \\* W \\* 3"):
        P._area_c.area_rgb(f, out, 64, 65, 16, 0, 0, 4, 4, lut)
    with pytest.raises(ValueError, match="lut"):
        P._area_c.area_rgb(f, out, 64, 64, 16, 0, 0, 4, 4, area_lut(2, 2))
    with pytest.raises(TypeError):
        P._area_c.area_rgb(f, out.tobytes(), 64, 64, 16, 0, 0, 4, 4, lut)  # out read only


@needs_c
def test_area_benchmark_script(benchmark_script, tmp_path):
    """benchmarks/area_resize.py checks the two agree, times both and writes the ratio."""
    import json

    from click.testing import CliRunner

    mod = benchmark_script("area_resize")
    out = tmp_path / "area.json"
    r = CliRunner().invoke(mod.main, ["--calls", "40", "--block", "10", "--json", str(out)])
    assert r.exit_code == 0, r.output
    d = json.loads(out.read_text())
    assert d["factors"] == [6, 6] and d["calls"] == 40
    assert d["c"]["p50_ms"] > 0 and d["opencv"]["p50_ms"] > 0
    lo, hi = d["ratio_p50_interval"]
    assert lo <= hi and d["ratio_p50"] == pytest.approx(d["c"]["p50_ms"] / d["opencv"]["p50_ms"])
    assert mod.ratio_interval([1.0, 1.0], [2.0, 2.0]) == [0.5, 0.5]
