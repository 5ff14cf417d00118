"""``--precision int8``: the int8 variant beside a model, checked to be quantised from that very file."""

import pytest
from _onnx_graphs import grid_with_targets, make_meta
from click.testing import CliRunner

from lyrn_runtime import precision
from lyrn_runtime.model_file import DIGEST_KEY, read_props


@pytest.fixture
def pair(const_model):
    """(float model, a function writing its would-be int8 variant with the given extra metadata)."""
    grids = grid_with_targets([([(0, 0)], 0.2, [1.0] * 6)])
    fp = const_model(*grids, name="edge.onnx")
    digest = read_props(fp.read_bytes())[DIGEST_KEY]

    def variant(**extra):
        props = {**make_meta().to_props(), **extra}
        return const_model(*grids, props=props, name="edge-int8.onnx")

    return fp, digest, variant


def test_fp32_is_the_file_given(pair):
    fp, _, _ = pair
    assert precision.variant(fp, "fp32") == fp
    assert precision.int8_path(fp).name == "edge-int8.onnx"


def test_int8_variant_made_from_the_model_is_found(pair):
    fp, digest, variant = pair
    q = variant(**{precision.QUANTIZATION_KEY: "int8 static QDQ", precision.QUANTIZED_FROM_KEY: digest})
    assert precision.variant(fp, "int8") == q


@pytest.mark.parametrize("extra, message", [
    (None, "no int8 variant"),
    ({}, "is not quantised"),
    ({precision.QUANTIZATION_KEY: "int8"}, "was not quantised from"),
    ({precision.QUANTIZATION_KEY: "int8", precision.QUANTIZED_FROM_KEY: "0" * 64}, "was not quantised from"),
    ({precision.QUANTIZATION_KEY: "int8", "lyrn.ioc_threshold": "0.5"}, "carries other metadata"),
])
def test_a_missing_plain_or_foreign_variant_is_refused(pair, extra, message):
    fp, digest, variant = pair
    if extra is not None:
        if message == "carries other metadata":  # made from these weights, with another threshold
            extra = {**extra, precision.QUANTIZED_FROM_KEY: digest}
        variant(**extra)
    with pytest.raises(precision.PrecisionError, match=message):
        precision.variant(fp, "int8")
    with pytest.raises(precision.PrecisionError, match="precision must be one of"):
        precision.variant(fp, "fp16")


def test_run_refuses_a_foreign_variant_before_anything_moves(pair):
    from lyrn_runtime.run import run_cmd

    fp, _, variant = pair
    variant(**{precision.QUANTIZATION_KEY: "int8", precision.QUANTIZED_FROM_KEY: "0" * 64})
    r = CliRunner().invoke(run_cmd, ["--sim", "--model", str(fp), "--precision", "int8"])
    assert r.exit_code == 2 and "--precision" in r.output and "not quantised from" in r.output
    r = CliRunner().invoke(run_cmd, ["--sim", "--oracle", "--precision", "int8"])
    assert r.exit_code == 2 and "--precision needs --model" in r.output
