"""``lyrn export``: a checkpoint's single-branch network (``LyrnNet.forward``) to ONNX for the runtime.

- Inputs ``image`` (B, 3, S_in, S_in) float32 RGB in [0, 1] and ``q`` (B, 6) float32 rad; outputs ``ioc``
  (B, S, S), ``V`` (B, S, S), ``u`` (B, S, S, 6); the batch axis is dynamic. ImageNet normalisation is
  inside the graph. Default opset 17 (TorchScript exporter; constant folding on).
- ``onnx.checker`` must pass and onnxruntime must match torch on random inputs (batch 2): the max abs
  difference of every output is printed and must be below 1e-4, else nothing is written.
- ``metadata_props``: the keys of docs/DESIGN.md (``lyrn_runtime.policy.REQUIRED_KEYS``); crop and full
  size come from the checkpoint's dataset config, else from the default calibration file.
- The header (``lyrn_runtime.model_file.ModelInfo``): producer lyrn and its version, ``--model-version``
  and a one-line ``--description`` (by default what the network maps, from the metadata).
- ``--int8``: onnxruntime static quantisation (``lyrn_train.quantize``: QDQ, per-channel, s8 weights / u8
  activations, the backbone's convolutions) calibrated on dataset images; the accuracy (Table I style, on
  those samples) and latency of fp32 and int8 are printed. ``lyrn quantize`` does the same for an
  exported file.
Files are written atomically (temporary file in the same folder, then rename).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.atomic import atomic_write_bytes
from lyrn_runtime.model_meta import IOC_THRESHOLD, ModelInfo, ModelMeta, stamp
from lyrn_train.presets import IOC_HEAD_KEY

PARITY_TOL = 1e-4
DEFAULT_OPSET = 17
OUTPUTS = ("ioc", "V", "u")


def config_digest(config: dict) -> str:
    """sha256 of the training config as canonical JSON (sorted keys)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def make_meta(
    preset, config: dict | None = None, version: str = "0", opset: int = DEFAULT_OPSET
) -> ModelMeta:
    """The metadata of a model of ``preset`` trained with ``config`` (a checkpoint's ``config``)."""
    from calibration.io import load as load_calibration
    from lyrn_runtime.control import MOMENTUM_ETA
    from lyrn_runtime.kinematics import T_FLANGE_TCP
    from lyrn_runtime.lyapunov import DEFAULT_CLF

    config = config or {}
    ds = config.get("dataset", {}) or {}
    if "crop" in ds and "full_size" in ds:
        crop, full_size = tuple(ds["crop"]), tuple(ds["full_size"])
    else:
        cal = load_calibration()
        crop, full_size = cal.crop, cal.image_size
    # the weight V and u were trained with (an IoC-only run's own loss has none: its init's, vu_lambda_diff)
    lam = (config.get("loss") or {}).get("lambda_diff", (config.get("train") or {}).get("lambda_diff", 0.0))
    lam = config.get("vu_lambda_diff", lam)
    return ModelMeta(
        version=str(version),
        preset=preset.name,
        input_size=preset.input_size,
        grid=preset.grid,
        crop=tuple(int(v) for v in crop),
        full_size=tuple(int(v) for v in full_size),
        resize="INTER_AREA",
        channel_order="RGB",
        normalisation="imagenet mean/std inside graph; input /255",
        ioc_threshold=IOC_THRESHOLD,
        momentum_eta=MOMENTUM_ETA,
        config_digest=config_digest(config),
        lambda_diff=float(lam),
        T_flange_tcp=np.asarray(T_FLANGE_TCP, float),
        opset=int(opset),
        extra={"lyrn.clf": json.dumps(ds.get("clf") or DEFAULT_CLF.to_dict(), sort_keys=True),
               **({} if preset.ioc_head == "linear" else {IOC_HEAD_KEY: preset.ioc_head})},
    )


def describe(meta: ModelMeta) -> str:
    """The default one-line description of a model with ``meta``."""
    return (
        f"LyRN {meta.preset} network: {meta.input_size} px RGB crop and joint angles -> "
        f"{meta.grid}x{meta.grid} cells of IoC, V and u"
    )


def model_info(
    meta: ModelMeta, model_version: int | None = None, description: str | None = None
) -> ModelInfo:
    """The header of a model with ``meta``; ``None`` keeps ``ModelInfo``'s default version and
    ``describe(meta)``. Raises ``ValueError`` for a version < 1 or a description that is not one line."""
    version = {} if model_version is None else {"model_version": int(model_version)}
    return ModelInfo(description=description or describe(meta), **version)


@dataclass
class ExportReport:
    path: str
    opset: int
    max_abs_diff: dict = field(default_factory=dict)  # output -> max |onnxruntime - torch|
    bytes: int = 0


def _torch_to_onnx_bytes(model, preset, opset: int) -> bytes:
    import torch

    S = preset.input_size
    args = (torch.rand(1, 3, S, S), torch.zeros(1, 6))
    dyn = {n: {0: "batch"} for n in ("image", "q", *OUTPUTS)}
    f = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            args,
            f,
            dynamo=False,
            input_names=["image", "q"],
            output_names=list(OUTPUTS),
            opset_version=opset,
            dynamic_axes=dyn,
            do_constant_folding=True,
        )
    return f.getvalue()


def _attach_metadata(onnx_bytes: bytes, meta: ModelMeta, info: ModelInfo | None = None) -> bytes:
    """``meta`` as ``metadata_props``, the header ``info`` (default ``model_info(meta)``), the digest."""
    import onnx

    m = onnx.load_from_string(onnx_bytes)
    del m.metadata_props[:]
    for k, v in meta.to_props().items():
        m.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(m, full_check=True)
    return stamp(m.SerializeToString(), info or model_info(meta))


def parity(model, onnx_bytes: bytes, preset, n: int = 2, seed: int = 0) -> dict:
    """Max abs difference of each output between torch and onnxruntime on random inputs (batch ``n``)."""
    import onnxruntime as ort
    import torch

    g = torch.Generator().manual_seed(seed)
    S = preset.input_size
    image = torch.rand(n, 3, S, S, generator=g)
    q = (torch.rand(n, 6, generator=g) * 2 - 1) * np.pi
    with torch.no_grad():
        ref = [t.numpy() for t in model(image, q)]
    sess = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    got = sess.run(list(OUTPUTS), {"image": image.numpy(), "q": q.numpy()})
    return {k: float(np.max(np.abs(a - b))) for k, a, b in zip(OUTPUTS, got, ref, strict=False)}


def export_model(
    model, out: str | os.PathLike, meta: ModelMeta, opset: int = DEFAULT_OPSET, info: ModelInfo | None = None
) -> ExportReport:
    """Export ``model`` (a ``LyrnNet``) with ``meta`` and the header ``info`` (default
    ``model_info(meta)``); raises ``click.ClickException`` on failed parity."""
    model = model.eval()
    data = _attach_metadata(_torch_to_onnx_bytes(model, model.preset, opset), meta, info)
    diffs = parity(model, data, model.preset)
    worst = max(diffs.values())
    if not np.isfinite(worst) or worst >= PARITY_TOL:
        raise click.ClickException(
            f"onnxruntime/torch parity failed: max abs diff {diffs} (limit {PARITY_TOL})"
        )
    atomic_write_bytes(out, data)
    return ExportReport(path=str(out), opset=opset, max_abs_diff=diffs, bytes=len(data))


def export_checkpoint(
    ckpt_path: str | os.PathLike,
    out: str | os.PathLike,
    opset: int = DEFAULT_OPSET,
    model_version: int | None = None,
    description: str | None = None,
):
    from lyrn_train.train import load_model  # a CheckpointError names a missing or corrupt file

    model, ckpt = load_model(ckpt_path)
    meta = make_meta(model.preset, ckpt.get("config"), ckpt.get("version", "0"), opset)
    info = model_info(meta, model_version, description)
    return export_model(model, out, meta, opset, info), model, ckpt


def random_model_onnx(
    preset_name: str = "edge", out: str | os.PathLike | None = None, seed: int = 0
) -> bytes:
    """A randomly initialised ``LyrnNet`` of ``preset_name`` as ONNX bytes with metadata (benchmarks, tests);
    written to ``out`` when given."""
    import torch

    from lyrn_train.network import LyrnNet
    from lyrn_train.presets import get_preset

    torch.manual_seed(seed)
    preset = get_preset(preset_name)
    model = LyrnNet(preset).eval()
    meta = make_meta(preset, {"random_init": True, "seed": seed}, "random")
    info = model_info(meta, description=f"randomly initialised {describe(meta)} (seed {seed})")
    data = _attach_metadata(_torch_to_onnx_bytes(model, preset, DEFAULT_OPSET), meta, info)
    if out is not None:
        atomic_write_bytes(out, data)
    return data


def _one_line(ctx, param, value: str | None) -> str | None:
    """Reject a --description that ``ModelInfo`` would refuse, before anything is exported."""
    if value is not None:
        try:
            ModelInfo(description=value)
        except ValueError as e:
            raise click.BadParameter(str(e)) from None
    return value


@click.command("export")
@click.argument("ckpt", type=click.Path(exists=True, dir_okay=False))
@click.option(
    "-o",
    "--output",
    "--out",
    "out",
    required=True,
    type=click.Path(dir_okay=False),
    help="Output ONNX file, e.g. exports/lyrn-edge.onnx.",
)
@click.option(
    "--opset",
    default=DEFAULT_OPSET,
    show_default=True,
    type=click.IntRange(13, 21),
    help="ONNX opset version.",
)
@click.option(
    "--int8", "int8", is_flag=True, help="Also write <out stem>-int8.onnx (static QDQ quantisation)."
)
@click.option(
    "--calib-data",
    type=click.Path(exists=True, file_okay=False),
    help="Dataset folder (lyrn datagen) whose images calibrate --int8.",
)
@click.option(
    "--calib-samples",
    default=64,
    show_default=True,
    type=click.IntRange(1, 10000),
    help="Number of calibration samples for --int8.",
)
@click.option(
    "--threads",
    default=2,
    show_default=True,
    type=click.IntRange(1, 64),
    help="onnxruntime intra-op threads for the int8 latency comparison.",
)
@click.option(
    "--model-version",
    default=ModelInfo.model_version,
    show_default=True,
    type=click.IntRange(1),
    help="The model's integer version, written as the ONNX model_version.",
)
@click.option(
    "--description",
    callback=_one_line,
    help="One-line description, written as the ONNX doc_string (default: what the network maps).",
)
@click.option(
    "--json", "json_path", type=click.Path(dir_okay=False), help="Write the export report here (JSON)."
)
def export_cmd(
    ckpt, out, opset, int8, calib_data, calib_samples, threads, model_version, description, json_path
):
    """Export CKPT's single-branch network to ONNX with the runtime's metadata (parity-checked vs torch)."""
    from lyrn_runtime.atomic import atomic_write_text

    if int8 and not calib_data:
        raise click.UsageError("--int8 needs --calib-data DIR (a dataset folder written by 'lyrn datagen')")
    rep, model, ck = export_checkpoint(ckpt, out, opset, model_version, description)
    diffs = ", ".join(f"{k} {v:.2e}" for k, v in rep.max_abs_diff.items())
    click.echo(
        f"wrote {out} ({rep.bytes / 1e6:.1f} MB, opset {opset}, preset {model.preset.name}); "
        f"parity vs torch max abs diff: {diffs} (limit {PARITY_TOL:g})"
    )
    report = {
        "path": rep.path,
        "opset": opset,
        "preset": model.preset.name,
        "bytes": rep.bytes,
        "parity_max_abs_diff": rep.max_abs_diff,
    }
    if int8:
        from lyrn_train.quantize import int8_report, load_calibration_samples, quantize_int8

        out8 = Path(out).with_name(Path(out).stem + "-int8.onnx")
        samples = load_calibration_samples(calib_data, calib_samples)
        meta = make_meta(model.preset, ck.get("config"), ck.get("version", "0"), opset)
        quantize_int8(out, out8, samples, meta, model_info(meta, model_version, description))
        r8 = int8_report(Path(out), out8, samples, threads)
        report["int8"] = {"path": str(out8), **r8}
        click.echo(f"wrote {out8}; on {r8['n_samples']} calibration samples:")
        click.echo(f"  {'':6s} {'mae_V':>8s} {'mae_u':>8s} {'ioc_acc':>8s} {'p50 ms':>8s} {'p99 ms':>8s}")
        for k in ("fp32", "int8"):
            m = r8[k]
            click.echo(
                f"  {k:6s} {m['mae_V']:8.4f} {m['mae_u']:8.4f} {m['ioc_acc@0.6']:8.4f} "
                f"{m['latency_ms']['p50']:8.2f} {m['latency_ms']['p99']:8.2f}"
            )
        click.echo(f"  int8 vs fp32 max abs diff: {r8['max_abs_diff_vs_fp32']}")
    if json_path:
        atomic_write_text(json_path, json.dumps(report, indent=2) + "\n")
