"""int8 variants of an exported model: onnxruntime static quantisation and its fp32 comparison.

``scope`` says which nodes become int8. ``backbone`` (the default) quantises the convolutions of the
ResNet backbone and the FPN, and a ``tower`` IoC head's own layers and FPN: they hold 94 % of the
``conv`` head network's multiply-adds (199 of 212 M), while the joint embedding, the trunk, the heads
and the kinematic head's chain of 67 MatMuls (partly float64) stay float. ``all`` is onnxruntime's
default (every supported op), which on the edge-dagger4 model moves V by up to the gap between two mugs'
values: 45 % grasp success on the first 40 Table III trajectories against 92.5 % in fp32. Calibration
images should be closed-loop states (a ``lyrn dagger`` folder), the distribution the policy sees.

    lyrn quantize exports/lyrn-edge.onnx --calib-data data/dagger-1 -o out/lyrn-edge-int8.onnx
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.atomic import atomic_write_bytes, atomic_write_text
from lyrn_runtime.model_file import DIGEST_KEY
from lyrn_runtime.model_meta import IOC_THRESHOLD, ModelInfo, ModelMeta, read_header, read_props, stamp
from lyrn_runtime.policy import Policy
from lyrn_runtime.precision import QUANTIZED_FROM_KEY

OUTPUTS = ("ioc", "V", "u")
#: name prefixes of the nodes each scope quantises (None: every op onnxruntime supports). A ``tower``
#: IoC head's model calls the backbone's stem and pyramid as methods, so its exporter names their nodes
#: at the top level (``/conv1/``, ``/layer1/``..``/layer4/``); the tower's own layers lie under
#: ``/ioc_tower/``.
SCOPES = {"backbone": ("/backbone/", "/fpn/", "/conv1/", "/layer1/", "/layer2/", "/layer3/", "/layer4/",
                       "/ioc_tower/"),
          "all": None}
#: activation-range estimators: onnxruntime's CalibrationMethod and its options
CALIBRATIONS = {"minmax": ("MinMax", ()), "percentile": ("Percentile", (("CalibPercentile", 99.999),))}


def nodes_in_scope(model, scope: str) -> list[str] | None:
    """Names of ``model``'s Conv nodes under ``scope``'s prefixes (``SCOPES``); None for ``all``."""
    if scope not in SCOPES:
        raise ValueError(f"quantisation scope must be one of {sorted(SCOPES)}, got {scope!r}")
    prefixes = SCOPES[scope]
    if prefixes is None:
        return None
    names = [n.name for n in model.graph.node if n.op_type == "Conv" and n.name.startswith(prefixes)]
    if not names:
        raise ValueError(f"no Conv node under {prefixes} in the model: scope {scope!r} quantises nothing")
    return names

def load_calibration_samples(folder: str | os.PathLike, n: int = 64) -> dict:
    """Up to ``n`` samples (image uint8 RGB, q, ioc, V, u, owner) from a dataset's first shards."""
    from lyrn_train.dataset import read_manifest

    folder = Path(folder)
    man = read_manifest(folder)
    keys = ("image", "q", "ioc", "V", "u", "owner")
    parts: dict = {k: [] for k in keys}
    have = 0
    for shard in man["shards"]:
        with np.load(folder / shard["name"], allow_pickle=False) as z:
            take = min(n - have, z["image"].shape[0])
            for k in keys:
                parts[k].append(z[k][:take])
        have += take
        if have >= n:
            break
    if have == 0:
        raise click.ClickException(f"dataset {folder} has no samples")
    return {k: np.concatenate(v) for k, v in parts.items()}


def _run_all(sess, samples: dict) -> dict:
    from lyrn_runtime.preprocess import to_network_input

    outs = {k: [] for k in OUTPUTS}
    for i in range(samples["image"].shape[0]):
        r = sess.run(
            list(OUTPUTS),
            {"image": to_network_input(samples["image"][i]), "q": samples["q"][i : i + 1].astype(np.float32)},
        )
        for k, v in zip(OUTPUTS, r, strict=False):
            outs[k].append(v[0])
    return {k: np.stack(v) for k, v in outs.items()}


def table1_metrics(pred: dict, samples: dict) -> dict:
    """MAE of V and u on object cells (``ioc > 0``, targets of the cell's owner) and IoC accuracy at 0.6."""
    from lyrn_train.dataset import cell_targets

    V_cell, u_cell = cell_targets(samples["V"], samples["u"], samples["owner"])
    obj = samples["ioc"] > 0
    return {
        "mae_V": float(np.mean(np.abs(pred["V"][obj] - V_cell[obj]))) if obj.any() else float("nan"),
        "mae_u": float(np.mean(np.abs(pred["u"][obj] - u_cell[obj]))) if obj.any() else float("nan"),
        "ioc_acc@0.6": float(np.mean((pred["ioc"] > IOC_THRESHOLD) == (samples["ioc"] > IOC_THRESHOLD))),
    }


def latency_ms(sess, samples: dict, n: int = 200) -> dict:
    from lyrn_runtime.preprocess import to_network_input

    feeds = {"image": to_network_input(samples["image"][0]), "q": samples["q"][:1].astype(np.float32)}
    for _ in range(10):
        sess.run(None, feeds)
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        sess.run(None, feeds)
        ts.append(time.perf_counter() - t)
    return {"p50": 1e3 * float(np.percentile(ts, 50)), "p99": 1e3 * float(np.percentile(ts, 99))}


def quantize_int8(
    fp32_path: str | os.PathLike,
    out: str | os.PathLike,
    samples: dict,
    meta: ModelMeta,
    info: ModelInfo | None = None,
    scope: str = "backbone",
    reduce_range: bool = False,
    calibrate: str = "minmax",
    keep_float: tuple[str, ...] = (),
) -> None:
    """Static QDQ int8 quantisation (per-channel weights) of the nodes in ``scope`` (``SCOPES``),
    calibrated on ``samples``; metadata and the header re-attached (``info``, default ``model_info(meta)``,
    its description marked int8). ``reduce_range``: 7-bit weights, so that the pairwise u8 x s8 products
    of AVX2 without VNNI cannot saturate their int16 sums. ``calibrate``: the activation ranges'
    estimator (``CALIBRATIONS``). ``keep_float``: Conv node names of the scope left in float (all must be
    in it)."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    if calibrate not in CALIBRATIONS:
        raise ValueError(f"calibrate must be one of {sorted(CALIBRATIONS)}, got {calibrate!r}")
    method, extra = CALIBRATIONS[calibrate]
    nodes = nodes_in_scope(onnx.load(str(fp32_path)), scope)
    if keep_float:
        unknown = sorted(set(keep_float) - set(nodes or ()))
        if unknown:
            raise ValueError(f"keep_float names nodes outside scope {scope!r}: {', '.join(unknown)}")
        nodes = [n for n in nodes if n not in set(keep_float)]
        if not nodes:
            raise ValueError("keep_float leaves no node to quantise")

    from lyrn_runtime.preprocess import to_network_input

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.i = 0

        def get_next(self):
            if self.i >= samples["image"].shape[0]:
                return None
            i, self.i = self.i, self.i + 1
            return {
                "image": to_network_input(samples["image"][i]),
                "q": samples["q"][i : i + 1].astype(np.float32),
            }

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d) / "int8.onnx"
        quantize_static(
            str(fp32_path),
            str(tmp),
            Reader(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_quantize=nodes,
            reduce_range=reduce_range,
            calibrate_method=getattr(CalibrationMethod, method),
            extra_options=dict(extra),
        )
        m = onnx.load(str(tmp))
    del m.metadata_props[:]
    props = meta.to_props()
    source_digest = read_props(Path(fp32_path).read_bytes()).get(DIGEST_KEY)
    if source_digest:  # what --precision int8 checks: this variant belongs to that float file
        props[QUANTIZED_FROM_KEY] = source_digest
    props["lyrn.quantization"] = (f"int8 static QDQ per-channel (onnxruntime), {calibrate} ranges"
                                  f"{', 7-bit weights' if reduce_range else ''}"
                                  f"{f', {len(keep_float)} convolution(s) kept float' if keep_float else ''}"
                                  f", scope {scope}")
    for k, v in props.items():
        m.metadata_props.add(key=k, value=v)
    if info is None:
        from lyrn_train.export import model_info

        info = model_info(meta)
    info = replace(info, description=_int8_description(info.description))
    atomic_write_bytes(out, stamp(m.SerializeToString(), info))


def _int8_description(description: str, tag: str = " (int8 static QDQ)") -> str:
    """``description`` marked as the int8 variant's (its "(fp32)" replaced, else the tag appended), cut to
    fit ``ModelInfo.MAX_DESCRIPTION``."""
    if tag.strip() in description:
        return description
    if "(fp32)" in description:
        return description.replace("(fp32)", tag.strip(), 1)[: ModelInfo.MAX_DESCRIPTION]
    return description[: ModelInfo.MAX_DESCRIPTION - len(tag)] + tag


def int8_report(fp32_path: Path, int8_path: Path, samples: dict, threads: int = 2) -> dict:
    fp = Policy.load(fp32_path, threads=threads).session
    q8 = Policy.load(int8_path, threads=threads).session
    p_fp, p_q8 = _run_all(fp, samples), _run_all(q8, samples)
    return {
        "n_samples": int(samples["image"].shape[0]),
        "fp32": {**table1_metrics(p_fp, samples), "latency_ms": latency_ms(fp, samples)},
        "int8": {**table1_metrics(p_q8, samples), "latency_ms": latency_ms(q8, samples)},
        "max_abs_diff_vs_fp32": {k: float(np.max(np.abs(p_fp[k] - p_q8[k]))) for k in OUTPUTS},
    }



@click.command("quantize")
@click.argument("model", type=click.Path(exists=True, dir_okay=False))
@click.option("--calib-data", type=click.Path(exists=True, file_okay=False), required=True,
              help="Dataset folder whose images calibrate the activations (closed-loop states: lyrn dagger).")
@click.option("--samples", "n_samples", type=click.IntRange(1), default=256, show_default=True,
              help="Calibration samples.")
@click.option("--scope", type=click.Choice(sorted(SCOPES)), default="backbone", show_default=True,
              help="backbone: the backbone's and FPN's convolutions only; all: every supported op.")
@click.option("--reduce-range", is_flag=True,
              help="7-bit weights: no int16 saturation on AVX2 CPUs without VNNI.")
@click.option("--calibrate", type=click.Choice(sorted(CALIBRATIONS)), default="minmax", show_default=True,
              help="Activation ranges: the calibration states' extremes, or their 99.999th percentile.")
@click.option("--keep-float", multiple=True, metavar="NODE",
              help="A Conv node of the scope to leave in float (repeatable; benchmarks/int8_sensitivity.py "
              "ranks them).")
@click.option("-o", "--output", "out", type=click.Path(dir_okay=False), required=True, help="int8 model.")
@click.option("--threads", type=click.IntRange(1), default=2, show_default=True,
              help="onnxruntime intra-op threads for the latency comparison.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the comparison here.")
def quantize_cmd(model, calib_data, n_samples, scope, reduce_range, calibrate, keep_float, out, threads,
                 json_path):
    """int8 variant of an exported MODEL (static QDQ), with its accuracy and latency against fp32."""
    data = Path(model).read_bytes()
    meta = Policy.load(model, threads=1).meta  # verifies the digest and the metadata
    props = read_props(data)
    if "lyrn.quantization" in props:
        raise click.UsageError(f"{model} is already quantised ({props['lyrn.quantization']})")
    h = read_header(data)
    info = ModelInfo(model_version=max(1, int(h.get("model_version") or 1)),
                     description=h.get("doc_string") or "lyrn model")
    if keep_float:
        import onnx

        unknown = sorted(set(keep_float) - set(nodes_in_scope(onnx.load(str(model)), scope) or ()))
        if unknown:
            raise click.BadParameter(f"not a Conv node of scope {scope!r}: {', '.join(unknown)}",
                                     param_hint="--keep-float")
    samples = load_calibration_samples(calib_data, n_samples)
    label = f"quantising ({scope}, {samples['image'].shape[0]} samples)"
    with click.progressbar(length=1, label=label) as bar:
        quantize_int8(model, out, samples, meta, info, scope=scope, reduce_range=reduce_range,
                      calibrate=calibrate, keep_float=tuple(keep_float))
        bar.update(1)
    r = int8_report(Path(model), Path(out), samples, threads)
    r.update(path=str(out), source=str(model), scope=scope, reduce_range=reduce_range, calibrate=calibrate,
             keep_float=list(keep_float), calib_data=str(calib_data))
    click.echo(f"wrote {out}; on {r['n_samples']} calibration samples:")
    click.echo(f"  {'':6s} {'mae_V':>8s} {'mae_u':>8s} {'ioc_acc':>8s} {'p50 ms':>8s} {'p99 ms':>8s}")
    for k in ("fp32", "int8"):
        m = r[k]
        click.echo(f"  {k:6s} {m['mae_V']:8.4f} {m['mae_u']:8.4f} {m['ioc_acc@0.6']:8.4f} "
                   f"{m['latency_ms']['p50']:8.2f} {m['latency_ms']['p99']:8.2f}")
    click.echo(f"  int8 vs fp32 max abs diff: {r['max_abs_diff_vs_fp32']}")
    if json_path:
        atomic_write_text(json_path, json.dumps(r, indent=2) + "\n")
