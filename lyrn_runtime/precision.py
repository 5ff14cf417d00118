"""The precision a model runs at: ``fp32`` (the file given) or ``int8`` (its static-QDQ variant).

``--precision int8`` on ``lyrn run`` and ``lyrn evaluate closed-loop`` replaces ``MODEL.onnx`` by
``MODEL-int8.onnx`` beside it (``lyrn quantize MODEL.onnx ... -o MODEL-int8.onnx``), after checking that
the variant is quantised and was made from this very file: its ``lyrn.quantized_from`` entry is the float
file's ``lyrn.model_sha256`` (graph and weights) and it carries the float file's metadata (preprocessing,
grid, thresholds). A variant of another model (an older export left beside a new one) is refused rather
than run.
"""

from __future__ import annotations

from pathlib import Path

from lyrn_runtime.errors import LyrnError
from lyrn_runtime.model_file import DIGEST_KEY, read_props

PRECISIONS = ("fp32", "int8")
INT8_SUFFIX = "-int8"  #: MODEL.onnx -> MODEL-int8.onnx
QUANTIZED_FROM_KEY = "lyrn.quantized_from"  #: the source's lyrn.model_sha256, written by lyrn quantize
QUANTIZATION_KEY = "lyrn.quantization"


class PrecisionError(LyrnError, ValueError):
    """No int8 variant beside the model, or one that is not quantised or belongs to another model."""


def int8_path(model: str | Path) -> Path:
    """Where the int8 variant of ``model`` lies: ``<stem>-int8.onnx`` in the same folder."""
    model = Path(model)
    return model.with_name(f"{model.stem}{INT8_SUFFIX}{model.suffix or '.onnx'}")


def variant(model: str | Path, precision: str = "fp32") -> Path:
    """The file to load for ``model`` at ``precision`` (``PRECISIONS``); raises ``PrecisionError`` with
    the reason when the int8 variant is missing, not quantised, or quantised from another file."""
    if precision not in PRECISIONS:
        raise PrecisionError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    model = Path(model)
    if precision == "fp32":
        return model
    q = int8_path(model)
    if not q.is_file():
        raise PrecisionError(f"no int8 variant of {model}: expected {q} (make it with 'lyrn quantize {model} "
                             f"--calib-data DAGGER_DIR --reduce-range --calibrate percentile -o {q}')")
    fp_props = read_props(model.read_bytes())
    source = fp_props.get(DIGEST_KEY)
    props = read_props(q.read_bytes())
    if QUANTIZATION_KEY not in props:
        raise PrecisionError(f"{q} is not quantised (no {QUANTIZATION_KEY} entry): not an int8 variant")
    made_from = props.get(QUANTIZED_FROM_KEY)
    if not source or made_from != source:
        raise PrecisionError(f"{q} was not quantised from {model} ({QUANTIZED_FROM_KEY} "
                             f"{(made_from or 'missing')[:12]}, the model's {DIGEST_KEY} "
                             f"{(source or 'missing')[:12]}): quantise this model again")
    differ = sorted(k for k, v in fp_props.items() if k != DIGEST_KEY and props.get(k) != v)
    if differ:  # the same weights with other metadata (thresholds, crop): the variant would run the old ones
        raise PrecisionError(f"{q} carries other metadata than {model} ({', '.join(differ)}): quantise this "
                             "model again")
    return q
