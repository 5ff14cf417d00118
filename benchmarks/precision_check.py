"""Which parts of the training forward may run in bfloat16: V, u and the Siamese finite difference
``(V^(q + d e_i) - V^(q)) / d`` of a trained network under autocast, against float32, on a dataset.

    .venv/bin/python benchmarks/precision_check.py --model exports/lyrn-edge.onnx --data DIR [--device cuda]

Modes: ``image`` autocasts the image path only (``TrainStep(model, torch.bfloat16)``, what ``lyrn train
--precision bf16`` runs); ``all`` autocasts the whole forward, head and Siamese pass included. Errors are
taken on the object cells (``ioc > 0``), the cells the loss uses, at the smallest perturbation of the
schedule (``DELTA_MIN``); the float32 forward is the reference.
"""

from __future__ import annotations

import json

import click
import numpy as np
import torch

from lyrn_train.dataset import LyrnDataset
from lyrn_train.loss import DELTA_MIN, TrainStep, differential_residuals
from lyrn_train.onnx_import import model_from_onnx


def forward(model, batch: dict, mode: str, delta: float) -> dict:
    cells = batch["ioc"] > 0
    if mode == "fp32":
        return TrainStep(model)(batch["image"], batch["q"], delta, cells)
    if mode == "image":
        return TrainStep(model, torch.bfloat16)(batch["image"], batch["q"], delta, cells)
    with torch.autocast(batch["image"].device.type, dtype=torch.bfloat16):
        out = TrainStep(model)(batch["image"], batch["q"], delta, cells)
    return {k: v.float() for k, v in out.items()}


def errors(ref: dict, out: dict, batch: dict, delta: float) -> dict:
    obj = batch["ioc"] > 0
    fd_ref = ((ref["V_perturbed"] - ref["V"][..., None]) / delta)[obj]  # (N, 6)
    fd = ((out["V_perturbed"] - out["V"][..., None]) / delta)[obj]
    r_ref = differential_residuals(ref["u"], ref["V"], ref["V_perturbed"], batch["JtQJ"], delta)[obj]
    r = differential_residuals(out["u"], out["V"], out["V_perturbed"], batch["JtQJ"], delta)[obj]
    return {
        "V_mae": float((out["V"] - ref["V"])[obj].abs().mean()),
        "V_ref_mean_abs": float(ref["V"][obj].abs().mean()),
        "u_mae": float((out["u"] - ref["u"])[obj].abs().mean()),
        "finite_difference_mae": float((fd - fd_ref).abs().mean()),
        "finite_difference_ref_mean_abs": float(fd_ref.abs().mean()),
        "diff_residual_mean_abs": float(r.abs().mean()),
        "diff_residual_ref_mean_abs": float(r_ref.abs().mean()),
    }


@click.command()
@click.option("--model", "model_path", required=True, help="Exported ONNX model (its weights are imported).")
@click.option("--data", required=True, help="Dataset folder of the model's preset.")
@click.option("--samples", default=32, show_default=True, help="Validation samples to run.")
@click.option("--device", default="cpu", show_default=True, help="'cpu' or 'cuda'.")
@click.option("--json", "json_path", default=None, help="Write the results here (JSON).")
def main(model_path, data, samples, device, json_path):
    torch.manual_seed(0)
    model = model_from_onnx(model_path).eval().to(device)
    ds = LyrnDataset(data, "train", preset=model.preset, max_samples=samples)
    batch = ds.batch(np.arange(min(samples, len(ds))), device=device)
    delta = DELTA_MIN
    with torch.no_grad():
        ref = forward(model, batch, "fp32", delta)
        rows = {m: errors(ref, forward(model, batch, m, delta), batch, delta) for m in ("image", "all")}
    out = {"model": model_path, "device": device, "delta_rad": delta, "samples": len(batch["q"]), **rows}
    for mode, r in rows.items():
        click.echo(
            f"{mode:6s} V MAE {r['V_mae']:.2e} (|V| {r['V_ref_mean_abs']:.2e})  u MAE {r['u_mae']:.2e}  "
            f"finite difference MAE {r['finite_difference_mae']:.2e} "
            f"(|dV/dq| {r['finite_difference_ref_mean_abs']:.2e})  |eq. 6 residual| "
            f"{r['diff_residual_mean_abs']:.3e} (fp32 {r['diff_residual_ref_mean_abs']:.3e})"
        )
    if json_path:
        with open(json_path, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
