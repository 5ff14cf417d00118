"""The pose baseline's ONNX file: ``PoseNet`` with input ``image`` (B, 3, I, I) and outputs ``conf``
(B, S, S) and ``keypoints`` (B, S, S, 9, 2), the metadata contract of every lyrn model (``ModelMeta``:
preprocessing, crop, grid, tool frame) plus ``lyrn.kind = pose``, the detection threshold and the mug
geometry the control points come from, so that ``lyrn_runtime.pbvs_policy`` needs nothing else."""

from __future__ import annotations

import io
import json
import os
import warnings
from dataclasses import asdict, replace

import numpy as np

from lyrn_runtime.atomic import atomic_write_bytes
from lyrn_runtime.model_meta import ModelInfo
from lyrn_runtime.objects import MUG
from lyrn_runtime.pose_decode import CONF_THRESHOLD
from lyrn_runtime.pose_model import KIND_KEY, POSE_KIND, POSE_OUTPUTS
from lyrn_train.export import DEFAULT_OPSET, PARITY_TOL, ExportReport, _attach_metadata, make_meta


def pose_meta(preset, config: dict, opset: int = DEFAULT_OPSET, conf_threshold: float = CONF_THRESHOLD):
    meta = make_meta(preset, config, str(config.get("version", "0")), opset)
    extra = {k: v for k, v in meta.extra.items() if k != "lyrn.clf"}
    extra.update(
        {
            KIND_KEY: POSE_KIND,
            "lyrn.clf": meta.extra["lyrn.clf"],  # the control law PBVS runs on the estimated goals
            "lyrn.pose.conf_threshold": repr(float(conf_threshold)),
            "lyrn.pose.mug": json.dumps(asdict(MUG), sort_keys=True),
        }
    )
    return replace(meta, extra=extra, lambda_diff=0.0)


def _to_onnx(model, opset: int) -> bytes:
    import torch

    S = model.preset.input_size
    f = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (torch.rand(1, 3, S, S),),
            f,
            dynamo=False,
            input_names=["image"],
            output_names=list(POSE_OUTPUTS),
            opset_version=opset,
            dynamic_axes={n: {0: "batch"} for n in ("image", *POSE_OUTPUTS)},
            do_constant_folding=True,
        )
    return f.getvalue()


def pose_parity(model, data: bytes, n: int = 2, seed: int = 0) -> dict:
    """Max |onnxruntime - torch| per output on ``n`` random images."""
    import onnxruntime as ort
    import torch

    g = torch.Generator().manual_seed(seed)
    S = model.preset.input_size
    x = torch.rand(n, 3, S, S, generator=g)
    with torch.no_grad():
        ref = [t.numpy() for t in model(x)]
    got = ort.InferenceSession(data, providers=["CPUExecutionProvider"]).run(
        list(POSE_OUTPUTS), {"image": x.numpy()}
    )
    return {k: float(np.max(np.abs(a - b))) for k, a, b in zip(POSE_OUTPUTS, got, ref, strict=True)}


def export_pose(
    model,
    out: str | os.PathLike,
    config: dict,
    opset: int = DEFAULT_OPSET,
    model_version: int = 1,
    description: str | None = None,
) -> ExportReport:
    """Export ``model`` (a ``PoseNet`` in eval mode) to ``out`` atomically after a parity check (keypoints
    are compared in px: the limit is ``PARITY_TOL`` times the input size)."""
    model = model.eval()
    meta = pose_meta(model.preset, config, opset)
    info = ModelInfo(
        model_version=int(model_version),
        description=description
        or (
            f"pose baseline ({meta.preset} backbone): {meta.input_size} px RGB crop -> "
            f"{meta.grid}x{meta.grid} cells of mug-centre confidence and 9 control points"
        ),
    )
    data = _attach_metadata(_to_onnx(model, opset), meta, info)
    diffs = pose_parity(model, data)
    limits = {"conf": PARITY_TOL, "keypoints": PARITY_TOL * model.preset.input_size}
    bad = {k: v for k, v in diffs.items() if not np.isfinite(v) or v >= limits[k]}
    if bad:
        raise ValueError(f"onnxruntime/torch parity failed: {diffs} (limits {limits})")
    atomic_write_bytes(out, data)
    return ExportReport(path=str(out), opset=opset, max_abs_diff=diffs, bytes=len(data))
