"""Training throughput (samples/s, with and without the Siamese L_diff) and torch inference latency
(batch 1, ms) of the LyRN presets on this CPU or a GPU. Random inputs and labels; a few seconds per preset.

    .venv/bin/python benchmarks/bench_train.py [--presets edge,paper] [--threads 2] [--json out.json]
    .venv/bin/python benchmarks/bench_train.py --device cuda --precision auto --batch edge=64,paper=16
"""

from __future__ import annotations

import json
import os
import statistics
import time

import click
import torch

from lyrn_train.loss import LossConfig, TrainStep, lyrn_loss
from lyrn_train.network import LyrnNet
from lyrn_train.presets import get_preset
from lyrn_train.train import PRECISIONS, TrainConfig


def random_batch(p, B: int, device: str = "cpu") -> dict:
    S = p.grid
    ioc = (torch.rand(B, S, S) > 0.8).float() * torch.rand(B, S, S)
    batch = {
        "image": torch.rand(B, 3, p.input_size, p.input_size),
        "q": torch.rand(B, 6) - 0.5,
        "ioc": ioc,
        "V_cell": torch.rand(B, S, S) * 0.1,
        "u_cell": torch.rand(B, S, S, 6) - 0.5,
        "JtQJ": torch.eye(6).repeat(B, 1, 1),
    }
    return {k: v.to(device) for k, v in batch.items()}


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def train_rate(model, batch: dict, lambda_diff: float, steps: int, autocast_dtype=None, device="cpu"):
    """(samples per second, CPU ms per sample) of full optimiser steps (forward, Siamese pass, backward,
    Adam); the image path under ``autocast_dtype`` (None: float32)."""
    step, cfg = TrainStep(model.train(), autocast_dtype), LossConfig(lambda_diff=lambda_diff)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    delta = 0.05 if lambda_diff > 0 else None
    times, cpu = [], []
    for i in range(steps + 1):  # first step: warm-up (oneDNN primitive creation)
        t0, c0 = time.perf_counter(), time.process_time()
        total, _ = lyrn_loss(step(batch["image"], batch["q"], delta, batch["ioc"] > 0), batch, cfg, 0.05)
        opt.zero_grad()
        total.backward()
        opt.step()
        _sync(device)
        if i:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    B = len(batch["q"])
    return B / statistics.median(times), 1e3 * statistics.median(cpu) / B


@torch.inference_mode()
def infer_ms(model, p, n: int, device: str = "cpu") -> float:
    model.eval()
    x, q = torch.rand(1, 3, p.input_size, p.input_size, device=device), torch.rand(1, 6, device=device)
    for _ in range(5):
        model(x, q)
    times = []
    for _ in range(n):
        _sync(device)
        t0 = time.perf_counter()
        model(x, q)
        _sync(device)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


@click.command()
@click.option("--presets", default="edge,paper", show_default=True, help="Comma-separated preset names.")
@click.option("--threads", type=click.IntRange(1), default=2, show_default=True, help="torch CPU threads.")
@click.option(
    "--batch",
    "batch_sizes",
    default="edge=32,paper=4",
    show_default=True,
    help="Training batch per preset (samples), e.g. edge=64.",
)
@click.option("--steps", type=click.IntRange(1), default=3, show_default=True, help="Timed optimiser steps.")
@click.option(
    "--infer-runs", type=click.IntRange(1), default=30, show_default=True, help="Timed batch-1 forwards."
)
@click.option("--device", default="cpu", show_default=True, help="'cpu' or 'cuda[:N]'.")
@click.option(
    "--precision",
    type=click.Choice(PRECISIONS),
    default=TrainConfig.precision,
    show_default=True,
    help="Image-path arithmetic, as 'lyrn train --precision'.",
)
@click.option("--json", "json_path", default=None, help="Write the table here (JSON).")
def main(presets, threads, batch_sizes, steps, infer_runs, device, precision, json_path):
    torch.set_num_threads(threads)
    dtype = TrainConfig(data="-", out="-", precision=precision).autocast_dtype(torch.device(device))
    bs = dict(kv.split("=") for kv in batch_sizes.split(","))
    rows = []
    click.echo(
        f"{'preset':8s} {'batch':>5s} {'train/s L_diff':>15s} {'train/s vanilla':>16s} {'infer ms b=1':>13s}"
    )
    for name in presets.split(","):
        p = get_preset(name)
        torch.manual_seed(0)
        model = LyrnNet(p).to(device)
        B = int(bs.get(name, 16))
        batch = random_batch(p, B, device)
        (r_diff, c_diff), (r_van, c_van) = (
            train_rate(model, batch, 0.1, steps, dtype, device),
            train_rate(model, batch, 0.0, steps, dtype, device),
        )
        row = {
            "preset": name,
            "batch": B,
            "threads": threads,
            "device": torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu",
            "autocast": None if dtype is None else str(dtype),
            "train_samples_per_s_diff": r_diff,
            "train_samples_per_s_vanilla": r_van,
            "train_cpu_ms_per_sample_diff": c_diff,  # CPU time over all threads: robust to a shared machine
            "train_cpu_ms_per_sample_vanilla": c_van,
            "infer_ms_batch1_torch": infer_ms(model, p, infer_runs, device),
            "load_average_1min": os.getloadavg()[0],
        }
        rows.append(row)
        click.echo(
            f"{name:8s} {B:5d} {row['train_samples_per_s_diff']:15.1f} "
            f"{row['train_samples_per_s_vanilla']:16.1f} {row['infer_ms_batch1_torch']:13.2f}   "
            f"(CPU ms/sample {c_diff:.1f} / {c_van:.1f}, load {row['load_average_1min']:.1f})"
        )
    if json_path:
        from calibration.io import atomic_write_text

        atomic_write_text(json_path, json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
