"""The shipped models (``lyrn_runtime.models``, ``lyrn models``) and the ONNX header (``model_meta``:
``ModelInfo``, ``read_header``, ``read_props``, ``stamp``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _onnx_graphs import grid_with_targets
from click.testing import CliRunner

from lyrn_runtime import __version__, models
from lyrn_runtime.cli import main
from lyrn_runtime.model_file import _fields
from lyrn_runtime.model_meta import (
    DIGEST_KEY,
    ModelInfo,
    PolicyLoadError,
    model_digest,
    read_header,
    read_props,
    stamp,
)
from lyrn_runtime.policy import Policy

EXPORTS = Path(__file__).resolve().parents[2] / "exports"
HEADER = {2, 3, 5, 6}  # ModelProto producer_name, producer_version, model_version, doc_string


def _body(data: bytes) -> list[bytes]:
    """Every top-level field but the header and the digest entry, as bytes in file order."""
    return [
        data[s:e]
        for n, _, s, a, e in _fields(data)
        if n not in HEADER and not (n == 14 and DIGEST_KEY.encode() in data[a:e])
    ]


@pytest.fixture
def model_file(const_model):
    return const_model(*grid_with_targets([([(1, 1)], 0.3, np.zeros(6))]))


# --- the header -------------------------------------------------------------------------------------------
def test_stamp_writes_the_header_and_keeps_everything_else(model_file):
    onnx = pytest.importorskip("onnx")
    data = model_file.read_bytes()
    assert read_header(data)["model_version"] == 0 and read_header(data)["doc_string"] == ""
    info = ModelInfo(description="a constant test model", model_version=7)
    out = stamp(data, info)
    assert read_header(out) == {
        "producer_name": "lyrn",
        "producer_version": __version__,
        "model_version": 7,
        "doc_string": "a constant test model",
    }
    assert _body(out) == _body(data)  # graph, weights, opsets, metadata: byte for byte
    assert read_props(out)[DIGEST_KEY] == model_digest(out) != model_digest(data)
    assert stamp(out, info) == out  # idempotent
    # the same bytes as onnx itself writes for those fields
    m = onnx.load_from_string(data)
    m.producer_name, m.producer_version, m.model_version = "lyrn", __version__, 7
    m.doc_string = "a constant test model"
    assert stamp(m.SerializeToString(), info) == out
    model_file.write_bytes(out)
    Policy.load(model_file, threads=1)  # the re-stamped digest verifies


def test_content_digest_ignores_the_header_and_follows_the_content(model_file, tmp_path):
    """Results name a model by ``content_sha256``: a re-stamped file keeps it, another weight changes it."""
    import hashlib

    from lyrn_runtime.model_meta import content_sha256, file_sha256

    data = model_file.read_bytes()
    stamped = tmp_path / "stamped.onnx"
    stamped.write_bytes(stamp(data, ModelInfo(description="another header", model_version=9)))
    assert content_sha256(stamped) == content_sha256(model_file)
    assert file_sha256(stamped) != file_sha256(model_file) == hashlib.sha256(data).hexdigest()
    assert content_sha256(model_file) == hashlib.sha256(b"".join(_body(data))).hexdigest()
    onnx = pytest.importorskip("onnx")
    m = onnx.load_from_string(data)
    m.metadata_props.add(key="lyrn.extra", value="1")  # what the runtime reads is content
    other = tmp_path / "other.onnx"
    other.write_bytes(m.SerializeToString())
    assert content_sha256(other) != content_sha256(model_file)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\xff\xff\xff not a model")
    assert content_sha256(junk) == hashlib.sha256(junk.read_bytes()).hexdigest()


def test_read_props_matches_onnxruntime(model_file):
    import onnxruntime as ort

    data = model_file.read_bytes()
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    assert read_props(data) == dict(sess.get_modelmeta().custom_metadata_map)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"description": ""}, "one non-empty line"),
        ({"description": "two\nlines"}, "one non-empty line"),
        ({"description": "x" * 201}, "at most 200"),
        ({"description": "ok", "model_version": 0}, r"\[1, 2\*\*63\)"),
        ({"description": "ok", "model_version": 1.5}, "integer"),
        ({"description": "ok", "model_version": True}, "integer"),
    ],
)
def test_model_info_rejects(kw, match):
    with pytest.raises(ValueError, match=match):
        ModelInfo(**kw)


# --- the shipped models -----------------------------------------------------------------------------------
def test_every_shipped_model_has_a_header_a_card_and_a_valid_digest():
    shipped = models.shipped()
    assert models.DEFAULT_MODEL in [m.name for m in shipped] and len(shipped) <= 4
    for m in shipped:
        assert m.digest_ok and m.model_sha256 == read_props(m.path.read_bytes())[DIGEST_KEY]
        assert m.model_version >= 1 and m.producer == f"lyrn {__version__}"
        ModelInfo(description=m.description, model_version=m.model_version)  # one line, in bounds
        assert m.card is not None and m.card.is_file()
        assert m.path.read_bytes() == (EXPORTS / f"{m.name}.onnx").read_bytes()
    assert models.card("lyrn-edge-int8").name == "lyrn-edge.md"


def test_the_default_model_loads():
    p = Policy.load(models.path(), threads=1)
    assert p.meta.preset == "edge" and models.path() == models.path(models.DEFAULT_MODEL)


def test_unknown_model_names_the_shipped_ones():
    with pytest.raises(models.UnknownModelError, match="no shipped model 'nope'; shipped: .*lyrn-edge"):
        models.path("nope")


def test_source_tree_fallback(monkeypatch):
    monkeypatch.setattr(models.importlib.util, "find_spec", lambda name: None)
    assert models.folder() == EXPORTS
    monkeypatch.setattr(models, "_SOURCE_EXPORTS", EXPORTS / "missing")
    with pytest.raises(models.UnknownModelError, match="not installed"):
        models.folder()


# --- the command ------------------------------------------------------------------------------------------
def test_lyrn_models_lists_name_version_size_digest_description_path(tmp_path):
    r = CliRunner().invoke(main, ["models", "--json", str(tmp_path / "m.json")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["default"] == models.DEFAULT_MODEL and doc["models"]
    for m in doc["models"]:
        assert f"{m['name']}" in r.output and m["path"] in r.output and m["description"] in r.output
        assert f"v{m['model_version']}  {m['bytes'] / 1e6:.1f} MB" in r.output
        assert f"{DIGEST_KEY} {m['model_sha256'][:12]}..." in r.output
        assert len(m["model_sha256"]) == 64 and m["digest_ok"] is True
    assert f"{models.DEFAULT_MODEL} (default)" in r.output


def test_lyrn_models_path():
    r = CliRunner().invoke(main, ["models", "path"])
    assert r.exit_code == 0 and r.output.strip() == str(models.path())
    r = CliRunner().invoke(main, ["models", "path", "nope"])
    assert r.exit_code == 1 and r.stderr.startswith("Error: no shipped model 'nope'")


def test_lyrn_models_stamp(model_file, tmp_path):
    before = model_file.read_bytes()
    out = tmp_path / "stamped.onnx"
    stamp_args = ["models", "stamp", str(model_file), "--model-version", "3", "--description", "const"]
    r = CliRunner().invoke(main, [*stamp_args, "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert model_file.read_bytes() == before and _body(out.read_bytes()) == _body(before)
    assert read_header(out.read_bytes())["model_version"] == 3
    Policy.load(out, threads=1)
    r = CliRunner().invoke(main, ["models", "stamp", str(model_file), "--model-version", "1",
                                  "--description", "two\nlines"])
    assert r.exit_code == 2 and "one non-empty line" in r.output and model_file.read_bytes() == before
    bad = bytearray(before)
    i = bad.index(np.float32(0.9).tobytes())
    bad[i] ^= 1
    model_file.write_bytes(bytes(bad))
    r = CliRunner().invoke(main, ["models", "stamp", str(model_file), "--model-version", "1",
                                  "--description", "x"])
    assert r.exit_code == 1 and "does not match its lyrn.model_sha256" in r.stderr
    with pytest.raises(PolicyLoadError):
        Policy.load(model_file, threads=1)
