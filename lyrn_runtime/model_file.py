"""A lyrn model file on the protobuf wire format (the top level of ``ModelProto`` only), so the runtime
needs no ``onnx`` package.

``lyrn.model_sha256`` (``DIGEST_KEY``) is the SHA-256 of the serialized model without its
``metadata_props`` (``model_digest``): the graph, its weights, the opsets and the IR version;
``stamp_digest`` appends it to serialized model bytes (``model_meta.verify_digest`` checks it). The header
(``ModelInfo``: ``producer_name`` "lyrn", ``producer_version`` lyrn's version, ``model_version`` the model's
integer version and ``doc_string`` a one-line description) is read (``read_header``) and written (``stamp``,
which also re-stamps the digest, since the digest covers the header), leaving every other field byte for
byte as it was. ``read_props`` returns the metadata as a dict; ``file_sha256`` and ``content_sha256`` are a
file's identities (its bytes; what it computes, header and digest entry left out).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from lyrn_runtime import __version__

DIGEST_KEY = "lyrn.model_sha256"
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
