"""The ONNX metadata contract of a lyrn model: ``ModelMeta`` (written by ``lyrn export``, read by
``Policy.load``), its validation, and the digest check that makes a corrupted file fail to load
(``verify_digest``).

Every value the runtime needs (crop, input size, grid, thresholds, tool frame) lives in the ONNX file's
``metadata_props`` (keys in ``REQUIRED_KEYS``, documented in docs/DESIGN.md). The file's bytes (the digest
``lyrn.model_sha256``, the header ``ModelInfo``, the props as a dict) are read and written on the protobuf
wire format by ``lyrn_runtime.model_file``, whose names this module re-exports.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from lyrn_runtime.errors import LyrnError
from lyrn_runtime.model_file import (  # noqa: F401  (re-exported: the model file's public names)
    DIGEST_KEY,
    ModelInfo,
    content_sha256,
    file_sha256,
    model_digest,
    read_header,
    read_props,
    stamp,
    stamp_digest,
)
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

IOC_THRESHOLD = 0.6  #: cells kept by the runtime (paper: IoC > 0.6); written into every exported model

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
