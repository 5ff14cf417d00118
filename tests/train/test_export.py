"""lyrn export: parity vs torch, checker, metadata the runtime reads, atomic write, CLI."""

import importlib.util

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
if importlib.util.find_spec("lyrn_train.network") is None:
    pytest.skip("lyrn_train.network is not there yet", allow_module_level=True)

from lyrn_runtime.policy import REQUIRED_KEYS, Policy  # noqa: E402
from lyrn_train.export import PARITY_TOL, export_model, make_meta  # noqa: E402


@pytest.fixture(scope="module")
def tiny():
    from lyrn_train.network import LyrnNet
    from lyrn_train.presets import get_preset

    torch.manual_seed(0)
    return LyrnNet(get_preset("tiny")).eval()


def test_export_parity_and_metadata(tiny, tmp_path):
    cfg = {
        "preset": tiny.preset.to_dict(),
        "loss": {"lambda_diff": 0.5},
        "dataset": {"crop": [256, 0, 768, 768], "full_size": [1280, 768]},
    }
    meta = make_meta(tiny.preset, cfg, "0.1.0")
    out = tmp_path / "exports" / "tiny.onnx"
    rep = export_model(tiny, out, meta)
    assert max(rep.max_abs_diff.values()) < PARITY_TOL
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temp file left
    pol = Policy.load(out, threads=1)
    assert pol.meta.to_props() == meta.to_props() and set(REQUIRED_KEYS) <= set(pol.meta.to_props())
    assert pol.meta.grid == 8 and pol.meta.input_size == 64 and pol.meta.lambda_diff == 0.5
    # dynamic batch
    x = np.random.default_rng(0).random((3, 3, 64, 64), dtype=np.float32)
    ioc, V, u = pol.session.run(["ioc", "V", "u"], {"image": x, "q": np.zeros((3, 6), np.float32)})
    assert ioc.shape == (3, 8, 8) and V.shape == (3, 8, 8) and u.shape == (3, 8, 8, 6)
    c = pol.step(np.zeros((768, 1280, 3), np.uint8), np.zeros(6))
    assert c.status in ("tracking", "no_target", "converged")


def test_export_cli(tiny, tmp_path):
    from click.testing import CliRunner

    from lyrn_train.export import export_cmd

    ckpt = tmp_path / "c.pt"
    torch.save(
        {
            "model": tiny.state_dict(),
            "config": {"preset": tiny.preset.to_dict()},
            "version": "t",
            "epoch": 0,
            "step": 0,
            "metrics": {},
        },
        ckpt,
    )
    out = tmp_path / "t.onnx"
    r = CliRunner().invoke(export_cmd, [str(ckpt), "-o", str(out), "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    assert "max abs diff" in r.output and out.exists()
    assert Policy.load(out).meta.full_size == (1280, 768)  # default calibration
    r = CliRunner().invoke(export_cmd, [str(ckpt), "-o", str(out), "--int8"])
    assert r.exit_code != 0 and "--calib-data" in r.output
