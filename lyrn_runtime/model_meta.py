"""The ONNX metadata contract of a lyrn model: ``ModelMeta`` (written by ``lyrn export``, read by
``Policy.load``), its validation, and the model digest that makes a corrupted file fail to load.

Every value the runtime needs (crop, input size, grid, thresholds, tool frame) lives in the ONNX file's
``metadata_props`` (keys in ``REQUIRED_KEYS``, documented in docs/DESIGN.md). ``lyrn.model_sha256`` is the
SHA-256 of the serialized model without its ``metadata_props`` (``model_digest``): the graph, its weights,
the opsets and the IR version. ``stamp_digest`` appends it to serialized model bytes and ``verify_digest``
checks it, both on the protobuf wire format directly, so the runtime needs no ``onnx`` package.

The ``ModelProto`` header (``ModelInfo``: ``producer_name`` "lyrn", ``producer_version`` lyrn's version,
``model_version`` the model's integer version and ``doc_string`` a one-line description) is read
(``read_header``) and written (``stamp``, which also re-stamps the digest, since the digest covers the
header) on the wire format too, leaving every other field byte for byte as it was.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lyrn_runtime import __version__
from lyrn_runtime.errors import LyrnError
from lyrn_runtime.preprocess import RESIZE_METHODS, CropResize


class PolicyLoadError(LyrnError, RuntimeError):
    """The ONNX file is missing, unreadable, corrupted, not a lyrn model, or has a missing or invalid
    metadata value (named)."""


#: metadata_props keys the runtime requires (all strings; JSON where structured), see docs/DESIGN.md.
REQUIRED_KEYS = (
    "lyrn.version",
    "lyrn.preset",
    "lyrn.input_size",
    "lyrn.grid",
    "lyrn.crop",
    "lyrn.full_size",
    "lyrn.resize",
    "lyrn.channel_order",
    "lyrn.normalisation",
    "lyrn.ioc_threshold",
    "lyrn.momentum_eta",
    "lyrn.config_digest",
    "lyrn.lambda_diff",
    "lyrn.T_flange_tcp",
    "lyrn.opset",
)
DIGEST_KEY = "lyrn.model_sha256"

IOC_THRESHOLD = 0.6  #: cells kept by the runtime (paper: IoC > 0.6); written into every exported model

_METADATA_FIELD = 14  # ModelProto.metadata_props
_LEN = 2  # protobuf wire type of length-delimited fields
_VARINT = 0  # protobuf wire type of integers
#: ModelProto header fields written by ``stamp``: number -> (ModelProto name, wire type, ModelInfo field)
_HEADER_FIELDS = {
    2: ("producer_name", _LEN, "producer_name"),
    3: ("producer_version", _LEN, "producer_version"),
    5: ("model_version", _VARINT, "model_version"),
    6: ("doc_string", _LEN, "description"),
}


# --- protobuf wire format (top level of ModelProto only) --------------------------------------------------
def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise ValueError("truncated or malformed varint")
        b = buf[i]
        value |= (b & 0x7F) << shift
        i += 1
        if not b & 0x80:
            return value, i
        shift += 7


def _encode_varint(v: int) -> bytes:
    out = bytearray()
    while True:
        b, v = v & 0x7F, v >> 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _fields(buf: bytes):
    """Yield ``(field_number, wire_type, start, payload_start, end)`` of each top-level field of ``buf``."""
    i = 0
    while i < len(buf):
        start = i
        tag, i = _varint(buf, i)
        number, wt = tag >> 3, tag & 7
        if wt == 0:
            _, j = _varint(buf, i)
        elif wt == 1:
            j = i + 8
        elif wt == _LEN:
            n, i = _varint(buf, i)
            j = i + n
        elif wt == 5:
            j = i + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wt} at byte {start}")
        if number == 0 or j > len(buf):
            raise ValueError(f"truncated or malformed field at byte {start}")
        yield number, wt, start, i, j
        i = j


def _entry(key: str, value: str) -> bytes:
    """A serialized ``StringStringEntryProto`` (key = 1, value = 2)."""
    k, v = key.encode(), value.encode()
    return b"\x0a" + _encode_varint(len(k)) + k + b"\x12" + _encode_varint(len(v)) + v


def _entry_key(payload: bytes) -> str | None:
    for number, wt, _, a, b in _fields(payload):
        if number == 1 and wt == _LEN:
            return payload[a:b].decode("utf-8", "replace")
    return None


def file_sha256(path) -> str:
    """sha256 (hex) of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def content_sha256(path) -> str:
    """The identity of a model in evaluation results: sha256 (hex) of every top-level field of the
    serialized ``ModelProto`` but the header (producer, version, description: what ``lyrn models stamp``
    rewrites) and the ``lyrn.model_sha256`` entry, in file order: the graph with its weights, opsets and
    the metadata the runtime reads. A re-stamped file keeps it; any change to what the model computes
    does not. For a file that is not a serialized ModelProto: the sha256 of its bytes."""
    data = Path(path).read_bytes()
    h = hashlib.sha256()
    try:
        for number, wt, start, a, end in _fields(data):
            if number in _HEADER_FIELDS:
                continue
            if number == _METADATA_FIELD and wt == _LEN and _entry_key(data[a:end]) == DIGEST_KEY:
                continue
            h.update(data[start:end])
    except (ValueError, IndexError, UnicodeDecodeError):
        return hashlib.sha256(data).hexdigest()
    return h.hexdigest()


def model_digest(model_bytes: bytes) -> str:
    """SHA-256 (hex) of every top-level field of a serialized ``ModelProto`` except ``metadata_props``,
    in file order: the graph with its weights, opset imports, IR version, functions."""
    h = hashlib.sha256()
    for number, _, start, _, end in _fields(model_bytes):
        if number != _METADATA_FIELD:
            h.update(model_bytes[start:end])
    return h.hexdigest()


def stamp_digest(model_bytes: bytes) -> bytes:
    """``model_bytes`` with its ``lyrn.model_sha256`` entry replaced by the current digest (appended)."""
    kept = bytearray()
    for number, wt, start, a, end in _fields(model_bytes):
        if number == _METADATA_FIELD and wt == _LEN and _entry_key(model_bytes[a:end]) == DIGEST_KEY:
            continue
        kept += model_bytes[start:end]
    entry = _entry(DIGEST_KEY, model_digest(bytes(kept)))
    tag = _encode_varint((_METADATA_FIELD << 3) | _LEN)
    return bytes(kept) + tag + _encode_varint(len(entry)) + entry


@dataclass(frozen=True)
class ModelInfo:
    """The ``ModelProto`` header of a lyrn model, written by ``lyrn export`` and ``lyrn models stamp``.

    ``model_version``: the model's version, an integer >= 1 that grows with each model shipped under one
    name (a variant, such as the int8 file, carries the version of the model it was made from).
    ``description``: one line (at most ``MAX_DESCRIPTION`` characters) saying what the model is."""

    description: str
    model_version: int = 1
    producer_name: str = "lyrn"
    producer_version: str = __version__

    MAX_DESCRIPTION = 200

    def __post_init__(self):
        if not isinstance(self.model_version, int) or isinstance(self.model_version, bool):
            raise ValueError(f"model_version must be an integer, got {self.model_version!r}")
        if not 1 <= self.model_version < 2**63:
            raise ValueError(f"model_version must be in [1, 2**63), got {self.model_version}")
        d = self.description
        if not isinstance(d, str) or not d.strip() or "\n" in d or "\r" in d:
            raise ValueError(f"description must be one non-empty line, got {d!r}")
        if len(d) > self.MAX_DESCRIPTION:
            raise ValueError(f"description must be at most {self.MAX_DESCRIPTION} characters, got {len(d)}")
        if not self.producer_name or not self.producer_version:
            raise ValueError("producer_name and producer_version must be non-empty")


def read_header(model_bytes: bytes) -> dict:
    """``{"producer_name", "producer_version", "model_version", "doc_string"}`` of a serialized
    ``ModelProto`` (protobuf defaults, "" and 0, for absent fields); raises ``ValueError`` on a
    malformed file."""
    out = {name: (0 if wt == _VARINT else "") for name, wt, _ in _HEADER_FIELDS.values()}
    for number, wt, _, a, end in _fields(model_bytes):
        name, want, _ = _HEADER_FIELDS.get(number, (None, None, None))
        if name is None or wt != want:
            continue
        out[name] = _varint(model_bytes, a)[0] if wt == _VARINT else model_bytes[a:end].decode("utf-8")
    return out


def read_props(model_bytes: bytes) -> dict:
    """The ``metadata_props`` of a serialized ``ModelProto`` as a dict (what onnxruntime's
    ``custom_metadata_map`` holds); raises ``ValueError`` on a malformed file."""
    props = {}
    for number, wt, _, a, end in _fields(model_bytes):
        if number == _METADATA_FIELD and wt == _LEN:
            payload = model_bytes[a:end]  # a StringStringEntryProto: key = 1, value = 2
            entry = {n: payload[i:j].decode("utf-8") for n, w, _, i, j in _fields(payload) if w == _LEN}
            props[entry.get(1, "")] = entry.get(2, "")
    return props


def _header_field(number: int, value) -> bytes:
    if _HEADER_FIELDS[number][1] == _VARINT:
        return _encode_varint(number << 3 | _VARINT) + _encode_varint(int(value))
    data = str(value).encode()
    return _encode_varint(number << 3 | _LEN) + _encode_varint(len(data)) + data


def stamp(model_bytes: bytes, info: ModelInfo) -> bytes:
    """``model_bytes`` with the header of ``info`` (in field-number order, as onnx serializes it) and its
    ``lyrn.model_sha256`` re-stamped; the graph, weights, opsets and metadata are kept byte for byte."""
    pending = sorted((n, _header_field(n, getattr(info, attr))) for n, (_, _, attr) in _HEADER_FIELDS.items())
    out = bytearray()
    for number, _, start, _, end in _fields(model_bytes):
        if number in _HEADER_FIELDS:
            continue
        while pending and pending[0][0] < number:
            out += pending.pop(0)[1]
        out += model_bytes[start:end]
    for _, field_bytes in pending:
        out += field_bytes
    return stamp_digest(bytes(out))


def verify_digest(model_bytes: bytes, props: dict, source: str = "model") -> None:
    """Raise ``PolicyLoadError`` unless ``props[DIGEST_KEY]`` is the digest of ``model_bytes``."""
    want = props.get(DIGEST_KEY)
    if want is None:
        raise PolicyLoadError(
            f"{source}: metadata lacks {DIGEST_KEY}, so its integrity cannot be checked "
            "(export it again with 'lyrn export')"
        )
    try:
        got = model_digest(model_bytes)
    except ValueError as e:
        raise PolicyLoadError(f"{source}: not a well-formed ONNX file ({e})") from None
    if got != want:
        raise PolicyLoadError(
            f"{source}: the model's content does not match its {DIGEST_KEY} (file corrupted or modified "
            f"after export): stored {want[:12]}..., computed {got[:12]}..."
        )


# --- the metadata -----------------------------------------------------------------------------------------
def _rigid(T: np.ndarray, tol: float = 1e-6) -> str | None:
    """None when ``T`` (4, 4) is a finite rigid transform, else why not."""
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return "must be a finite 4x4 matrix"
    R = T[:3, :3]
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        return f"last row must be [0, 0, 0, 1], got {T[3].tolist()}"
    if np.max(np.abs(R.T @ R - np.eye(3))) > tol or abs(np.linalg.det(R) - 1.0) > tol:
        return "rotation must be orthonormal with determinant +1"
    if np.max(np.abs(T[:3, 3])) > 1.0:
        return f"translation {T[:3, 3].tolist()} m is implausible for a tool frame (|t_i| <= 1 m)"
    return None


@dataclass(frozen=True)
class ModelMeta:
    """The parsed ``metadata_props`` of a lyrn ONNX model, validated by ``from_props``."""

    version: str
    preset: str
    input_size: int  # px, square network input
    grid: int  # S, output cells per side
    crop: tuple  # (x0, y0, w, h) px in the full frame
    full_size: tuple  # (W, H) px of the full frame
    resize: str
    channel_order: str
    normalisation: str
    ioc_threshold: float
    momentum_eta: float
    config_digest: str
    lambda_diff: float
    T_flange_tcp: np.ndarray  # (4, 4)
    opset: int
    extra: dict = field(default_factory=dict)  # any other lyrn.* keys, as strings

    @classmethod
    def from_props(cls, props: dict, source: str = "model") -> ModelMeta:
        missing = [k for k in REQUIRED_KEYS if k not in props]
        if missing:
            raise PolicyLoadError(
                f"{source}: metadata_props lacks {missing} (was it written by 'lyrn export'?)"
            )

        def parse(key, fn):
            try:
                return fn(props[key])
            except (ValueError, TypeError, json.JSONDecodeError) as e:
                raise PolicyLoadError(f"{source}: metadata {key}={props[key]!r} is invalid: {e}") from None

        def ints(s):
            v = json.loads(s)
            if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                raise ValueError("expected a JSON list of integers")
            return tuple(v)

        meta = cls(
            version=props["lyrn.version"],
            preset=props["lyrn.preset"],
            input_size=parse("lyrn.input_size", int),
            grid=parse("lyrn.grid", int),
            crop=parse("lyrn.crop", ints),
            full_size=parse("lyrn.full_size", ints),
            resize=props["lyrn.resize"],
            channel_order=props["lyrn.channel_order"],
            normalisation=props["lyrn.normalisation"],
            ioc_threshold=parse("lyrn.ioc_threshold", float),
            momentum_eta=parse("lyrn.momentum_eta", float),
            config_digest=props["lyrn.config_digest"],
            lambda_diff=parse("lyrn.lambda_diff", float),
            T_flange_tcp=parse("lyrn.T_flange_tcp",
                               lambda s: np.asarray(json.loads(s), dtype=float).reshape(4, 4)),
            opset=parse("lyrn.opset", int),
            extra={k: v for k, v in props.items() if k.startswith("lyrn.") and k not in REQUIRED_KEYS},
        )
        why = meta.problem()
        if why is not None:
            raise PolicyLoadError(f"{source}: {why}")
        return meta

    def problem(self) -> str | None:
        """None when every value is usable by the runtime, else the first problem (key, bound, value)."""
        if self.channel_order != "RGB":
            return f"lyrn.channel_order must be 'RGB', got {self.channel_order!r}"
        if self.resize not in RESIZE_METHODS:
            return f"lyrn.resize must be one of {sorted(RESIZE_METHODS)}, got {self.resize!r}"
        if not 8 <= self.input_size <= 4096:
            return f"lyrn.input_size must be in [8, 4096] px, got {self.input_size}"
        if not 1 <= self.grid <= self.input_size:
            return f"lyrn.grid must be in [1, input_size={self.input_size}] cells, got {self.grid}"
        if len(self.crop) != 4 or len(self.full_size) != 2:
            return f"lyrn.crop needs 4 values and lyrn.full_size 2, got {self.crop} and {self.full_size}"
        if not all(8 <= v <= 16384 for v in self.full_size):
            return f"lyrn.full_size must be in [8, 16384] px, got {self.full_size}"
        try:
            CropResize(crop=self.crop, full_size=self.full_size, input_size=self.input_size)
        except ValueError as e:
            return f"lyrn.crop: {e}"
        if not (np.isfinite(self.ioc_threshold) and 0.0 <= self.ioc_threshold < 1.0):
            return f"lyrn.ioc_threshold must be in [0, 1), got {self.ioc_threshold}"
        if not (np.isfinite(self.momentum_eta) and 0.0 <= self.momentum_eta < 1.0):
            return f"lyrn.momentum_eta must be in [0, 1), got {self.momentum_eta}"
        if not np.isfinite(self.lambda_diff) or self.lambda_diff < 0:
            return f"lyrn.lambda_diff must be finite and >= 0, got {self.lambda_diff}"
        why = _rigid(np.asarray(self.T_flange_tcp, float))
        if why is not None:
            return f"lyrn.T_flange_tcp {why}"
        if not 7 <= self.opset <= 30:
            return f"lyrn.opset must be in [7, 30], got {self.opset}"
        return None

    def to_props(self) -> dict:
        """The inverse of ``from_props`` (what ``lyrn export`` writes; the digest is stamped after)."""
        props = {
            "lyrn.version": self.version,
            "lyrn.preset": self.preset,
            "lyrn.input_size": str(self.input_size),
            "lyrn.grid": str(self.grid),
            "lyrn.crop": json.dumps(list(self.crop)),
            "lyrn.full_size": json.dumps(list(self.full_size)),
            "lyrn.resize": self.resize,
            "lyrn.channel_order": self.channel_order,
            "lyrn.normalisation": self.normalisation,
            "lyrn.ioc_threshold": repr(float(self.ioc_threshold)),
            "lyrn.momentum_eta": repr(float(self.momentum_eta)),
            "lyrn.config_digest": self.config_digest,
            "lyrn.lambda_diff": repr(float(self.lambda_diff)),
            "lyrn.T_flange_tcp": json.dumps(np.asarray(self.T_flange_tcp, float).tolist()),
            "lyrn.opset": str(self.opset),
        }
        props.update({k: v for k, v in self.extra.items() if k != DIGEST_KEY})
        return props

    @property
    def crop_resize(self) -> CropResize:
        return CropResize(crop=self.crop, full_size=self.full_size, input_size=self.input_size)
