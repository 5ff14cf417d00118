"""Offline metrics of paper Table I on a dataset split; the same function feeds the per-epoch log.

Keys of ``offline_metrics`` (object cells = target ``ioc > 0``, as in the loss; ``*_conf`` = only the
cells the runtime would keep, target ``ioc > 0.6``):
- ``V_mae``, ``V_mre``, ``u_mae``, ``u_mre`` (MRE = |y - y^| / (|y| + 1e-3), u averaged over the 6 joints),
  ``V_mae_conf``, ``u_mae_conf``;
- ``diff_error``: mean |eq. 6 residual| over object cells and joints, without lambda_diff, at the
  perturbation ``delta`` (default the schedule's floor, 0.003 rad, so epochs and runs compare);
- ``ioc_precision``, ``ioc_recall``: predicted ``ioc^ > 0.6`` against target ``ioc > 0.6``; ``ioc_mae``;
- ``empty_clear``: of the ``n_empty`` samples without a mug, the share with no cell predicted above 0.6
  (the frames the runtime reports ``no_target`` on; None without such samples);
- ``n_samples``, ``n_object_cells``, ``score`` = 0.2 V_mae + u_mae (the ``best.pt`` criterion: eq. 4 weights);
- ``V_by_bin``: on the kept cells (target ``ioc > 0.6``), binned by the target V (edges ``V_BIN_EDGES``):
  cells, mean target V, mean predicted V, their ratio (``bias`` < 1: V predicted low, the failure that
  makes the policy stop short) and the MAE (``offline_metrics(..., bins=False)`` skips it).
"""

from __future__ import annotations

import click
import numpy as np
import torch

from lyrn_runtime.model_meta import IOC_THRESHOLD  # the runtime's, written into every model
from lyrn_train.dataset import LyrnDataset
from lyrn_train.loss import DELTA_MIN, LossConfig, TrainStep, differential_residuals

MRE_EPS = 1e-3
#: target-V bin edges of ``V_by_bin`` (the shaped cLf: 1e-4 ~ the convergence test, 1e-2 ~ 5-8 cm out)
V_BIN_EDGES = (0.0, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1, float("inf"))


def _binned_V(V_hat: torch.Tensor, V: torch.Tensor) -> dict:
    """Per-bin sums over cells: count, target V, predicted V, |error| (each (n_bins,) float64)."""
    edges = torch.tensor(V_BIN_EDGES[1:-1], dtype=V.dtype, device=V.device)
    b = torch.bucketize(V, edges, right=True)
    nb = len(V_BIN_EDGES) - 1

    def sums(x):
        return torch.bincount(b, weights=x.double(), minlength=nb).cpu().numpy()

    return {"bin_n": sums(torch.ones_like(V)), "bin_V": sums(V), "bin_V_hat": sums(V_hat),
            "bin_ae": sums((V_hat - V).abs())}


def _batch_sums(out: dict, batch: dict, delta: float, bins: bool = True) -> dict:
    obj = batch["ioc"] > 0
    conf = batch["ioc"] > IOC_THRESHOLD
    eV = (out["V"] - batch["V_cell"]).abs()  # (B, S, S)
    eu = (out["u"] - batch["u_cell"]).abs()  # (B, S, S, 6)
    r = differential_residuals(out["u"], out["V"], out["V_perturbed"], batch["JtQJ"], delta).abs()
    pred = out["ioc"] > IOC_THRESHOLD
    binned = _binned_V(out["V"][conf], batch["V_cell"][conf]) if bins else {}
    return binned | {
        "n_obj": obj.sum(),
        "n_conf": conf.sum(),
        "V_ae": eV[obj].sum(),
        "V_re": (eV / (batch["V_cell"].abs() + MRE_EPS))[obj].sum(),
        "u_ae": eu[obj].sum() / 6,
        "u_re": (eu / (batch["u_cell"].abs() + MRE_EPS))[obj].sum() / 6,
        "V_ae_conf": eV[conf].sum(),
        "u_ae_conf": eu[conf].sum() / 6,
        "diff": r[obj].sum() / 6,
        "tp": (pred & conf).sum(),
        "pred_pos": pred.sum(),
        "ioc_ae": (out["ioc"] - batch["ioc"]).abs().sum(),
        "cells": torch.tensor(obj.numel()),
        "n_empty": (~obj.flatten(1).any(1)).sum(),
        "empty_clear": (~obj.flatten(1).any(1) & ~pred.flatten(1).any(1)).sum(),
    }


@torch.no_grad()
def offline_metrics(
    model,
    dataset: LyrnDataset,
    batch_size: int = 64,
    delta: float = DELTA_MIN,
    max_samples: int | None = None,
    device: str = "cpu",
    bins: bool = True,
) -> dict:
    """Table I metrics of ``model`` on every sample of ``dataset`` (no augmentation); see module doc."""
    was_training = model.training
    model.eval()
    step = TrainStep(model)
    n = len(dataset) if max_samples is None else min(len(dataset), max_samples)
    acc: dict = {}
    for i in range(0, n, batch_size):
        batch = dataset.batch(np.arange(i, min(n, i + batch_size)), device=device)
        for k, v in _batch_sums(
            step(batch["image"], batch["q"], delta, batch["ioc"] > 0), batch, delta, bins
        ).items():
            acc[k] = acc.get(k, 0.0) + (v if isinstance(v, np.ndarray) else float(v))
    model.train(was_training)
    return _finish(acc, n)


def _finish(a: dict, n: int) -> dict:
    n_obj, n_conf = max(a["n_obj"], 1.0), max(a["n_conf"], 1.0)
    m = {
        "V_mae": a["V_ae"] / n_obj,
        "V_mre": a["V_re"] / n_obj,
        "u_mae": a["u_ae"] / n_obj,
        "u_mre": a["u_re"] / n_obj,
        "V_mae_conf": a["V_ae_conf"] / n_conf,
        "u_mae_conf": a["u_ae_conf"] / n_conf,
        "diff_error": a["diff"] / n_obj,
        "ioc_precision": a["tp"] / max(a["pred_pos"], 1.0),
        "ioc_recall": a["tp"] / n_conf,
        "ioc_mae": a["ioc_ae"] / max(a["cells"], 1.0),
        "empty_clear": a["empty_clear"] / a["n_empty"] if a["n_empty"] else None,
        "n_empty": int(a["n_empty"]),
        "n_samples": n,
        "n_object_cells": int(a["n_obj"]),
    }
    cfg = LossConfig()
    m["score"] = cfg.lambda_V * m["V_mae"] + cfg.lambda_u * m["u_mae"]
    if "bin_n" in a:
        m["V_by_bin"] = [
            {
                "V_range": [lo, hi],
                "cells": int(c),
                "V_mean": float(v / c) if c else None,
                "V_hat_mean": float(vh / c) if c else None,
                "bias": float(vh / v) if c and v > 0 else None,
                "V_mae": float(e / c) if c else None,
            }
            for lo, hi, c, v, vh, e in zip(V_BIN_EDGES[:-1], V_BIN_EDGES[1:], a["bin_n"], a["bin_V"],
                                           a["bin_V_hat"], a["bin_ae"], strict=True)
        ]
    return m


@click.command("offline")
@click.argument("ckpt", type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--data",
    "data",
    required=True,
    type=click.Path(exists=True, file_okay=False),
    help="Dataset folder written by 'lyrn datagen' (manifest.json + shard-*.npz).",
)
@click.option(
    "--split",
    type=click.Choice(["val", "train"]),
    default="val",
    show_default=True,
    help="Which split to evaluate (scene-level 90/10 split of the dataset).",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Write the metrics here (JSON; V dimensionless, u in rad/s, delta in rad).",
)
@click.option(
    "--batch-size", type=click.IntRange(1), default=64, show_default=True, help="Samples per batch."
)
@click.option(
    "--delta",
    type=click.FloatRange(min=0, min_open=True),
    default=DELTA_MIN,
    show_default=True,
    help="Joint perturbation of the differential-error metric, rad.",
)
@click.option(
    "--max-samples", type=click.IntRange(1), default=None, help="Evaluate only the first N samples."
)
@click.option(
    "--threads", type=click.IntRange(1), default=2, show_default=True, help="CPU threads for torch."
)
def offline_cmd(ckpt, data, split, json_path, batch_size, delta, max_samples, threads):
    """Table I metrics (MAE/MRE of V and u, differential error, IoC precision/recall at 0.6) of CKPT."""
    import json

    from calibration.io import atomic_write_text
    from lyrn_train.train import load_model

    torch.set_num_threads(threads)
    model, ck = load_model(ckpt)
    ds = LyrnDataset(data, split, preset=model.preset, max_samples=max_samples)
    m = offline_metrics(model, ds, batch_size=batch_size, delta=delta)
    m.update(
        {"checkpoint": str(ckpt), "epoch": ck.get("epoch"), "data": str(data), "split": split, "delta": delta}
    )
    units = {"V_mae": "(V units)", "V_mre": "(ratio |dV| / (|V| + 1e-3))", "u_mae": "rad/s",
             "u_mre": "(ratio |du| / (|u| + 1e-3))", "diff_error": "(V units)", "ioc_precision": "(fraction)",
             "ioc_recall": "(fraction)"}
    for k, unit in units.items():
        click.echo(f"{k:>14s}: {m[k]:.5f} {unit}")
    click.echo("V on kept cells, by target V:  range | cells | mean V | mean V_hat | V_hat/V | MAE")
    for r in m["V_by_bin"]:
        if r["cells"]:
            click.echo(f"  [{r['V_range'][0]:g}, {r['V_range'][1]:g}) | {r['cells']} | {r['V_mean']:.4f} | "
                       f"{r['V_hat_mean']:.4f} | {r['bias']:.2f} | {r['V_mae']:.4f}")
    if json_path:
        atomic_write_text(json_path, json.dumps(m, indent=2))
