"""Which convolutions' int8 quantisation moves the network's V and u the most, on held-out closed-loop states.

.venv/bin/python benchmarks/int8_sensitivity.py --model exports/lyrn-edge.onnx --data data/dagger-r1 \
    [--calib 64] [--heldout 200] [--json out/int8-sensitivity.json]

For each Conv node of the ``backbone`` scope, a variant with only that node in int8 (``lyrn quantize``'s
settings: static QDQ, per-channel, ``--reduce-range``, ``--calibrate percentile``, calibrated on the
dataset's first ``--calib`` states), and one with every node: the mean and max |V - V_fp32| and
|u - u_fp32| over the cells the float model keeps (IoC > 0.6) of the dataset's last ``--heldout`` states,
and the node's share of the scope's multiply-adds. Printed most harmful first; the nodes to try with
``lyrn quantize --keep-float NODE``.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import click
import numpy as np


def _heldout(folder: Path, n: int) -> dict:
    from lyrn_train.dataset import read_manifest

    man = read_manifest(folder)
    keys = ("image", "q")
    parts: dict = {k: [] for k in keys}
    have = 0
    for shard in reversed(man["shards"]):
        with np.load(folder / shard["name"], allow_pickle=False) as z:
            for k in keys:
                parts[k].insert(0, z[k])
        have += len(parts["q"][0])
        if have >= n:
            break
    return {k: np.concatenate(v)[-n:] for k, v in parts.items()}


def _deviation(sess, samples: dict, ref: dict, kept: np.ndarray) -> dict:
    from lyrn_train.quantize import _run_all

    p = _run_all(sess, samples)
    dV, du = np.abs(p["V"] - ref["V"])[kept], np.abs(p["u"] - ref["u"])[kept]
    return {"dV_mean": float(dV.mean()), "dV_max": float(dV.max()), "du_mean": float(du.mean()),
            "du_max": float(du.max()), "ioc_flips": float(np.mean((p["ioc"] > 0.6) != (ref["ioc"] > 0.6)))}


def _conv_macs(model: str) -> dict:
    from lyrn_runtime.floor import network_cost

    return {p.name: p.macs for p in network_cost(model)["products"] if p.op == "Conv"}


@click.command()
@click.option("--model", type=click.Path(exists=True, dir_okay=False), default="exports/lyrn-edge.onnx",
              show_default=True)
@click.option("--data", type=click.Path(exists=True, file_okay=False), required=True,
              help="Closed-loop states (lyrn dagger): the first calibrate, the last are held out.")
@click.option("--calib", default=64, show_default=True, help="Calibration states.")
@click.option("--heldout", default=200, show_default=True, help="Held-out states.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None)
def main(model, data, calib, heldout, json_path):
    import onnx

    from lyrn_runtime.policy import Policy
    from lyrn_train.quantize import _run_all, load_calibration_samples, nodes_in_scope, quantize_int8

    fp = Policy.load(model, threads=2)
    samples = load_calibration_samples(data, calib)
    held = _heldout(Path(data), heldout)
    ref = _run_all(fp.session, held)
    kept = ref["ioc"] > 0.6
    names = nodes_in_scope(onnx.load(str(model)), "backbone")
    macs = _conv_macs(model)
    total = sum(macs.get(n, 0) for n in names) or 1
    rows = {}
    bar = click.progressbar(length=len(names) + 1, label="variants")
    with tempfile.TemporaryDirectory() as d, bar:
        for i, node in enumerate([None, *names]):
            out = Path(d) / f"v{i}.onnx"
            keep = () if node is None else tuple(n for n in names if n != node)
            quantize_int8(model, out, samples, fp.meta, reduce_range=True, calibrate="percentile",
                          keep_float=keep)
            rows["all" if node is None else node] = {
                **_deviation(Policy.load(out, threads=2).session, held, ref, kept),
                "macs_share": 1.0 if node is None else macs.get(node, 0) / total,
            }
            bar.update(1)
    print(f"{int(kept.sum())} kept cells of {heldout} held-out states; one node in int8 at a time:")
    print(f"{'node':52s} {'MACs':>6s} {'|dV| mean':>10s} {'max':>7s} {'|du| mean':>10s} {'max':>7s}")
    order = ["all"] + sorted(names, key=lambda n: -rows[n]["du_mean"])
    for n in order:
        r = rows[n]
        print(f"{n:52s} {100 * r['macs_share']:5.1f}% {r['dV_mean']:10.2e} {r['dV_max']:7.4f} "
              f"{r['du_mean']:10.2e} {r['du_max']:7.3f}")
    if json_path:
        from lyrn_runtime.atomic import atomic_write_text

        atomic_write_text(json_path, json.dumps({"model": model, "data": data, "calib": calib,
                                                 "heldout": heldout, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
