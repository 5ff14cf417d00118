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


def test_export_writes_the_header(tiny, tmp_path):
    from click.testing import CliRunner

    from lyrn_runtime import __version__
    from lyrn_runtime.model_meta import read_header
    from lyrn_train.export import describe, export_cmd

    meta = make_meta(tiny.preset, {"preset": tiny.preset.to_dict()}, "0.1.0")
    out = tmp_path / "h.onnx"
    export_model(tiny, out, meta)
    assert read_header(out.read_bytes()) == {
        "producer_name": "lyrn",
        "producer_version": __version__,
        "model_version": 1,
        "doc_string": describe(meta),
    }
    assert describe(meta).startswith("LyRN tiny network: 64 px") and "8x8 cells" in describe(meta)
    ckpt = tmp_path / "c.pt"
    torch.save({"model": tiny.state_dict(), "config": {"preset": tiny.preset.to_dict()}, "version": "t",
                "epoch": 0, "step": 0, "metrics": {}}, ckpt)
    args = [str(ckpt), "-o", str(out), "--model-version", "3", "--description", "the tiny test network"]
    r = CliRunner().invoke(export_cmd, args)
    assert r.exit_code == 0, r.output
    h = read_header(out.read_bytes())
    assert h["model_version"] == 3 and h["doc_string"] == "the tiny test network"
    Policy.load(out, threads=1)  # the digest covers the header and verifies
    r = CliRunner().invoke(export_cmd, [str(ckpt), "-o", str(tmp_path / "n.onnx"), "--description", "a\nb"])
    assert r.exit_code == 2 and "one non-empty line" in r.output and not (tmp_path / "n.onnx").exists()


def test_int8_variant_carries_the_header_of_its_source(tiny, tmp_path):
    from lyrn_runtime.model_meta import read_header
    from lyrn_train.export import model_info
    from lyrn_train.quantize import quantize_int8

    meta = make_meta(tiny.preset, {"preset": tiny.preset.to_dict()}, "0.1.0")
    info = model_info(meta, 2, "the tiny test network")
    export_model(tiny, tmp_path / "f.onnx", meta, info=info)
    rng = np.random.default_rng(0)
    samples = {"image": rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8), "q": np.zeros((2, 6))}
    quantize_int8(tmp_path / "f.onnx", tmp_path / "q.onnx", samples, meta, info)
    h = read_header((tmp_path / "q.onnx").read_bytes())
    assert h["producer_name"] == "lyrn" and h["model_version"] == 2
    assert h["doc_string"] == "the tiny test network (int8 static QDQ)"
    from lyrn_train.quantize import _int8_description

    assert _int8_description("net e4 (fp32): a grid") == "net e4 (int8 static QDQ): a grid"
    assert _int8_description("net e4 (int8 static QDQ): a grid") == "net e4 (int8 static QDQ): a grid"
    assert Policy.load(tmp_path / "q.onnx", threads=1).meta.extra["lyrn.quantization"].startswith("int8")
    # the variant names its source, so --precision int8 takes it for f.onnx and for no other file
    from lyrn_runtime import precision

    (tmp_path / "q.onnx").rename(tmp_path / "f-int8.onnx")
    assert precision.variant(tmp_path / "f.onnx", "int8") == tmp_path / "f-int8.onnx"
    other = make_meta(tiny.preset, {"preset": tiny.preset.to_dict()}, "0.2.0")
    export_model(tiny, tmp_path / "g.onnx", other)
    (tmp_path / "f-int8.onnx").rename(tmp_path / "g-int8.onnx")
    with pytest.raises(precision.PrecisionError, match="not quantised from"):
        precision.variant(tmp_path / "g.onnx", "int8")


def test_quantize_scope_keeps_the_heads_float_and_the_cli_compares(tiny, tmp_path, dataset_writer):
    """``backbone`` scope: only the backbone's and FPN's convolutions get QuantizeLinear inputs; ``lyrn
    quantize`` writes the variant of an exported file with its comparison, and refuses to quantise twice."""
    import json

    import onnx
    from click.testing import CliRunner

    from lyrn_train.quantize import SCOPES, nodes_in_scope, quantize_cmd

    meta = make_meta(tiny.preset, {"preset": tiny.preset.to_dict()}, "0.1.0")
    export_model(tiny, tmp_path / "f.onnx", meta)
    names = nodes_in_scope(onnx.load(str(tmp_path / "f.onnx")), "backbone")
    assert names and all(n.startswith(SCOPES["backbone"]) for n in names)
    assert nodes_in_scope(onnx.load(str(tmp_path / "f.onnx")), "all") is None
    with pytest.raises(ValueError, match="scope"):
        nodes_in_scope(onnx.load(str(tmp_path / "f.onnx")), "heads")
    dataset_writer(tmp_path / "d", n=8, seed=1)
    data = tmp_path / "d"
    args = [str(tmp_path / "f.onnx"), "--calib-data", str(data), "--samples", "4",
            "-o", str(tmp_path / "q.onnx"), "--threads", "1", "--json", str(tmp_path / "q.json")]
    r = CliRunner().invoke(quantize_cmd, args)
    assert r.exit_code == 0, r.output
    q = onnx.load(str(tmp_path / "q.onnx"))
    produced_by = {o: n for n in q.graph.node for o in n.output}
    for n in q.graph.node:
        if n.op_type == "Conv":
            src = produced_by.get(n.input[1])
            quantised = src is not None and src.op_type == "DequantizeLinear"
            assert quantised == n.name.startswith(SCOPES["backbone"]), n.name
    rep = json.loads((tmp_path / "q.json").read_text())
    assert rep["scope"] == "backbone" and rep["n_samples"] == 4 and np.isfinite(rep["int8"]["mae_V"])
    assert Policy.load(tmp_path / "q.onnx", threads=1).meta.extra["lyrn.quantization"].endswith("backbone")
    again = CliRunner().invoke(quantize_cmd, [str(tmp_path / "q.onnx"), "--calib-data", str(data),
                                              "-o", str(tmp_path / "qq.onnx")])
    assert again.exit_code == 2 and "already quantised" in again.output
    bad = CliRunner().invoke(quantize_cmd, [str(tmp_path / "f.onnx"), "--calib-data", str(data),
                                            "--keep-float", "/heads/Conv", "-o", str(tmp_path / "k.onnx")])
    assert bad.exit_code == 2 and "not a Conv node of scope 'backbone'" in bad.output
    assert not (tmp_path / "k.onnx").exists()


@pytest.mark.parametrize("head", ["conv", "tower"])
def test_quantize_backbone_scope_is_every_feature_convolution(head, tmp_path):
    """The ``backbone`` scope holds exactly the convolutions of the backbone, the FPN and a ``tower``
    head's own layers (counted on the torch modules), whatever names the exporter gives them: a tower
    model's stem and pyramid are exported at the top level."""
    from dataclasses import replace

    import onnx

    from lyrn_train.network import LyrnNet
    from lyrn_train.presets import get_preset
    from lyrn_train.quantize import nodes_in_scope

    torch.manual_seed(0)
    net = LyrnNet(replace(get_preset("tiny"), ioc_head=head)).eval()
    export_model(net, tmp_path / "m.onnx", make_meta(net.preset, {"preset": net.preset.to_dict()}, "0.1.0"))
    feature_modules = [net.backbone, net.fpn] + ([net.ioc_tower] if head == "tower" else [])
    n_feature_convs = sum(isinstance(m, torch.nn.Conv2d) for f in feature_modules for m in f.modules())
    names = nodes_in_scope(onnx.load(str(tmp_path / "m.onnx")), "backbone")
    assert len(names) == n_feature_convs
    assert not [n for n in names if n.startswith(("/ioc_branch/", "/reg_branch/", "/trunk/", "/embed"))]


def test_quantize_reduce_range_and_percentile_ranges(tiny, tmp_path):
    """``reduce_range``: every quantised Conv weight within +-64 (7 bits); ``percentile``: every activation
    range narrower than the extremes' (``minmax``); both named in the model's quantisation record."""
    import onnx
    from onnx import numpy_helper

    from lyrn_train.quantize import quantize_int8

    meta = make_meta(tiny.preset, {"preset": tiny.preset.to_dict()}, "0.1.0")
    export_model(tiny, tmp_path / "f.onnx", meta)
    rng = np.random.default_rng(3)
    samples = {"image": rng.integers(0, 256, (6, 64, 64, 3), dtype=np.uint8), "q": rng.normal(0, 1, (6, 6))}

    def quantised(name, **kw):
        quantize_int8(tmp_path / "f.onnx", tmp_path / name, samples, meta, **kw)
        m = onnx.load(str(tmp_path / name))
        inits = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
        produced_by = {o: n for n in m.graph.node for o in n.output}
        weights, act_scales = [], {}
        for n in m.graph.node:
            if n.op_type == "Conv" and produced_by.get(n.input[1]) is not None:
                dq = produced_by[n.input[1]]
                if dq.op_type == "DequantizeLinear" and dq.input[0] in inits:
                    weights.append(inits[dq.input[0]])
            if n.op_type == "QuantizeLinear" and n.input[1] in inits and n.input[0] not in inits:
                act_scales[n.input[0]] = float(inits[n.input[1]])
        record = Policy.load(tmp_path / name, threads=1).meta.extra["lyrn.quantization"]
        return weights, act_scales, record

    w8, s8, r8 = quantised("q8.onnx")
    w7, _, r7 = quantised("q7.onnx", reduce_range=True)
    _, sp, rp = quantised("qp.onnx", calibrate="percentile")
    assert w8 and len(w7) == len(w8)
    assert max(int(np.abs(w).max()) for w in w8) > 64  # 8-bit weights use the range
    assert all(np.abs(w.astype(int)).max() <= 64 for w in w7)  # 255 * 64 * 2 fits int16
    assert set(sp) == set(s8) and all(sp[k] < s8[k] for k in s8)  # the 0.001 % tails clipped
    assert "7-bit weights" in r7 and "minmax ranges" in r8 and "7-bit" not in r8 and "percentile ranges" in rp
    with pytest.raises(ValueError, match="calibrate"):
        quantize_int8(tmp_path / "f.onnx", tmp_path / "x.onnx", samples, meta, calibrate="entropy")


def test_quantize_keep_float_leaves_the_named_convolutions_float(tiny, tmp_path):
    import onnx

    from lyrn_train.quantize import nodes_in_scope, quantize_int8

    meta = make_meta(tiny.preset, {"preset": tiny.preset.to_dict()}, "0.1.0")
    export_model(tiny, tmp_path / "f.onnx", meta)
    names = nodes_in_scope(onnx.load(str(tmp_path / "f.onnx")), "backbone")
    rng = np.random.default_rng(4)
    samples = {"image": rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8), "q": rng.normal(0, 1, (4, 6))}
    keep = (names[0], names[-1])
    quantize_int8(tmp_path / "f.onnx", tmp_path / "q.onnx", samples, meta, keep_float=keep)
    q = onnx.load(str(tmp_path / "q.onnx"))
    produced_by = {o: n for n in q.graph.node for o in n.output}
    for n in q.graph.node:
        if n.op_type == "Conv" and n.name in names:
            src = produced_by.get(n.input[1])
            assert (src is not None and src.op_type == "DequantizeLinear") == (n.name not in keep), n.name
    record = Policy.load(tmp_path / "q.onnx", threads=1).meta.extra["lyrn.quantization"]
    assert "2 convolution(s) kept float" in record
    with pytest.raises(ValueError, match="outside scope"):
        quantize_int8(tmp_path / "f.onnx", tmp_path / "x.onnx", samples, meta, keep_float=("/heads/Conv",))
    with pytest.raises(ValueError, match="no node to quantise"):
        quantize_int8(tmp_path / "f.onnx", tmp_path / "x.onnx", samples, meta, keep_float=tuple(names))
