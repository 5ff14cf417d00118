"""Training loop of paper IV-C: Adam, lr 1e-3 x 0.1 every 15 epochs, batch 64, L_reg + Siamese L_diff.

Outputs in ``OUT``: ``log.jsonl`` (one JSON line per epoch: mean train loss terms, validation metrics of
``lyrn_train.evaluate.offline_metrics``, lr, perturbation, seconds), ``last.pt`` and ``best.pt``
(lowest validation ``score``), each written atomically every epoch and loadable with
``torch.load(weights_only=True)`` / ``lyrn_train.train.load_model``.

Exact resume: all randomness of epoch e (sample order, augmentation) comes from
``np.random.default_rng([seed, e])`` and the model initialisation from ``torch.manual_seed(seed)``, so
``--resume`` restarts after the last finished epoch with the saved model, optimiser, step count and
best score and reproduces the uninterrupted run (same threads, same device). The lr and the perturbation
are functions of the epoch only.

Data parallel: launched with ``torchrun`` (``WORLD_SIZE`` set), W ranks train under
DistributedDataParallel (NCCL on CUDA, gloo on CPU) on every W-th sample of each global batch of
``batch_size`` samples, as one process would on the whole batch (``lyrn_train.distributed``); rank 0
evaluates, logs and saves. ``precision`` "auto" runs the image path in bfloat16 on a CUDA device that has
it (the head and L_diff stay float32, ``loss.TrainStep``) and everything in float32 on the CPU.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

import click
import numpy as np
import torch

from lyrn_runtime.model_meta import file_sha256
from lyrn_train.checkpoints import (
    RESUME_KEYS,
    CheckpointError,
    build_model,
    load_teacher,
    load_weights,
    make_checkpoint,
    read_checkpoint,
)
from lyrn_train.dataset import Augment, LyrnDataset
from lyrn_train.distributed import Dist
from lyrn_train.evaluate import offline_metrics
from lyrn_train.loss import LossConfig, TrainStep, cell_counts, delta_schedule, lyrn_loss
from lyrn_train.network import save_checkpoint
from lyrn_train.train_config import TrainConfig


def _rewrite_log(path: Path, last_epoch: int) -> None:
    """Keep only the log lines of epochs <= ``last_epoch`` (after a resume)."""
    if not path.exists():
        return
    rows = [ln for ln in path.read_text().splitlines() if ln.strip()]
    path.write_text("".join(ln + "\n" for ln in rows if json.loads(ln)["epoch"] <= last_epoch))


# ----------------------------------------------------------------------------- one epoch
def epoch_batches(cfg: TrainConfig, n: int, epoch: int, world: int = 1):
    """(the epoch's global batches, each sorted sample indices, the epoch's Generator). Batch norm needs
    two samples and every rank one, so a batch shorter than ``max(2, world)`` is left out."""
    rng = np.random.default_rng([cfg.seed, epoch])
    order = rng.permutation(n)
    if cfg.max_samples_per_epoch:
        order = order[: cfg.max_samples_per_epoch]
    batches = [np.sort(order[i : i + cfg.batch_size]) for i in range(0, len(order), cfg.batch_size)]
    return [b for b in batches if len(b) >= max(2, world)], rng


def _step(step_fn, opt, batch: dict, loss_cfg: LossConfig, delta: float, dist: Dist, teacher=None) -> dict:
    """One optimiser step on this rank's part of a global batch; the global batch's loss terms.
    ``teacher``: the frozen model of ``TrainConfig.distill`` (None without one)."""
    out = step_fn(batch["image"], batch["q"], delta if loss_cfg.lambda_diff > 0 else None, batch["ioc"] > 0)
    t_out = None
    if teacher is not None:
        with torch.no_grad():
            _, V_t, u_t = teacher(batch["image"], batch["q"])
        t_out = {"V": V_t, "u": u_t}
    counts = None if dist.world == 1 else dist.all_sum(cell_counts(batch))
    total, terms = lyrn_loss(out, batch, loss_cfg, delta, counts, teacher=t_out)
    opt.zero_grad(set_to_none=True)
    (total if dist.world == 1 else total * dist.world).backward()  # DDP averages the ranks' gradients
    opt.step()
    if dist.world == 1:
        return terms
    summed = dist.all_sum(torch.stack(list(terms.values())))
    return dict(zip(terms, summed, strict=True))


def train_epoch(step_fn, opt, ds: LyrnDataset, cfg: TrainConfig, epoch: int, dist: Dist, show: bool,
                teacher=None):
    """One pass; returns (mean loss terms, optimiser steps done, samples seen by all ranks)."""
    batches, rng = epoch_batches(cfg, len(ds), epoch, dist.world)
    loss_cfg, delta = cfg.loss_config(), delta_schedule(epoch)
    aug = Augment() if cfg.augment else None
    sums, status = {}, [""]
    bar = click.progressbar(batches, label=f"epoch {epoch}", item_show_func=lambda _: status[0])
    with bar if show else contextlib.nullcontext(batches) as it:
        for idx in it:
            rows = dist.rank_rows(len(idx))
            draw = None if aug is None else aug.draw(rng, len(idx), ds.input_size).take(rows)
            batch = ds.batch(idx[rows], augment=aug, device=dist.device, draw=draw)
            terms = _step(step_fn, opt, batch, loss_cfg, delta, dist, teacher)
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v)
            status[0] = " ".join(f"{k} {float(v):.4f}" for k, v in terms.items())
    n = max(len(batches), 1)
    return {k: v / n for k, v in sums.items()}, len(batches), int(sum(len(b) for b in batches))


def _recalibrate_from_data(model, ds: LyrnDataset, cfg: TrainConfig, device) -> None:
    """Batch-norm statistics of an ONNX-initialised model from the first training samples of a
    seeded order (``onnx_import.recalibrate_batchnorm``; the eval-mode function is unchanged)."""
    from lyrn_train.onnx_import import recalibrate_batchnorm

    order = np.random.default_rng([cfg.seed, 10**6]).permutation(len(ds))[: cfg.bn_recalibration_samples]
    chunks = [np.sort(order[i : i + cfg.batch_size]) for i in range(0, len(order), cfg.batch_size)]
    batches = ((b["image"], b["q"]) for b in (ds.batch(c, device=device) for c in chunks))
    n = recalibrate_batchnorm(model, batches)
    click.echo(f"init: batch-norm statistics from {n} training samples", err=True)


def trainable_parameters(model, trainable: str) -> list:
    """The parameters ``trainable`` (``train_config.TRAINABLE``) names; the others get
    ``requires_grad = False``."""
    keep = list(model.parameters()) if trainable == "all" else ioc_parameters(model)
    ids = {id(p) for p in keep}
    for p in model.parameters():
        p.requires_grad_(id(p) in ids)
    return keep


def ioc_parameters(model) -> list:
    """The IoC head's own weights: its branch, and its tower where it has one (``Preset.ioc_head``)."""
    return [p for m in model.ioc_head_modules() for p in m.parameters()]


def best_criterion(metrics: dict, trainable: str) -> float:
    """What ``best.pt`` minimises: the validation ``score`` (V and u, eq. 4 weights), or for an IoC-only
    fine-tune, whose V and u do not change, the IoC's mean absolute error."""
    return float(metrics["score"] if trainable == "all" else metrics["ioc_mae"])


def set_train_mode(model, trainable: str) -> None:
    """``model.train()``, except that a partial fine-tune keeps the frozen part in eval mode (batch-norm
    statistics frozen too) and only the IoC head's modules in train mode (a tower's batch norms learn)."""
    if trainable == "all":
        model.train()
    else:
        model.eval()
        for m in model.ioc_head_modules():
            m.train()


def _teacher(cfg: TrainConfig, model, device):
    """The frozen teacher of ``cfg.distill``, its file pinned by ``cfg.distill_sha256`` (set on the first
    run, checked on a resume: a teacher that changed under a run is refused)."""
    digest = file_sha256(cfg.distill)
    if cfg.distill_sha256 and digest != cfg.distill_sha256:
        raise CheckpointError(f"--distill {cfg.distill}: the teacher changed since the run began (sha256 "
                              f"{digest[:12]}..., the run's {cfg.distill_sha256[:12]}...)")
    cfg.distill_sha256 = digest
    return load_teacher(cfg.distill, model).to(device)


# ----------------------------------------------------------------------------- the run
def train(cfg: TrainConfig, resume: bool = False, show_progress: bool = True) -> list[dict]:
    """Train (or resume) to ``cfg.epochs`` or the time limit; returns this invocation's log rows."""
    t_start = time.monotonic()
    torch.set_num_threads(cfg.threads)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise click.ClickException(
            f"--device {cfg.device}: torch {torch.__version__} sees no CUDA device (built for CUDA "
            f"{torch.version.cuda}); train on the CPU with --device cpu"
        )
    dist = Dist(cfg.device)
    out = Path(cfg.out)
    model = build_model(cfg).to(dist.device)
    opt = torch.optim.Adam(trainable_parameters(model, cfg.trainable), lr=cfg.lr)
    start_epoch, step, best = 0, 0, float("inf")
    if resume:
        ck = read_checkpoint(out / "last.pt", dist.device, require=RESUME_KEYS)
        load_weights(model, ck, out / "last.pt")
        opt.load_state_dict(ck["optimizer"])
        start_epoch, step, best = ck["epoch"] + 1, ck["step"], ck["best_score"]
        if dist.main:
            _rewrite_log(out / "log.jsonl", ck["epoch"])
    train_ds = LyrnDataset(cfg.data, "train", preset=model.preset)
    val_ds = LyrnDataset(cfg.data, "val", preset=model.preset, max_samples=cfg.val_max_samples)
    if cfg.init and str(cfg.init).endswith(".onnx") and not resume and cfg.trainable == "all":
        _recalibrate_from_data(model, train_ds, cfg, dist.device)  # a frozen model keeps the file's exactly
    step_fn = dist.wrap(TrainStep(model, cfg.autocast_dtype(dist.device), ioc_only=cfg.trainable == "ioc"))
    teacher = _teacher(cfg, model, dist.device) if cfg.distill else None
    rows = []
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.monotonic()
        for g in opt.param_groups:
            g["lr"] = cfg.lr_at(epoch)
        set_train_mode(model, cfg.trainable)
        terms, n_steps, n_samples = train_epoch(
            step_fn, opt, train_ds, cfg, epoch, dist, show_progress and dist.main, teacher
        )
        step += n_steps
        t_train = time.monotonic() - t0
        if dist.main:
            metrics = offline_metrics(model, val_ds, batch_size=cfg.batch_size, device=dist.device)
            score = best_criterion(metrics, cfg.trainable)
            best_now = score < best
            best = min(best, score)
            ck = make_checkpoint(model, opt, cfg, epoch, step, metrics, best, train_ds.manifest,
                                 train_ds.manifests[1:])
            save_checkpoint(out / "last.pt", ck)
            if best_now:
                save_checkpoint(out / "best.pt", ck)
            row = {
                "epoch": epoch,
                "step": step,
                "lr": cfg.lr_at(epoch),
                "delta": delta_schedule(epoch),
                "lambda_diff": cfg.lambda_diff,
                "lambda_hardneg": cfg.lambda_hardneg,
                "lambda_distill": cfg.lambda_distill,
                "train": terms,
                "val": metrics,
                "best": best_now,
                "samples": n_samples,
                "ranks": dist.world,
                "seconds_train": t_train,
                "seconds": time.monotonic() - t0,
                "samples_per_s": n_samples / max(t_train, 1e-9),
            }
            with open(out / "log.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
            rows.append(row)
            click.echo(
                f"epoch {epoch}: loss {terms.get('total', float('nan')):.4f}  val V_mae "
                f"{metrics['V_mae']:.4f} u_mae {metrics['u_mae']:.4f} diff {metrics['diff_error']:.4f} "
                f"ioc P/R {metrics['ioc_precision']:.3f}/{metrics['ioc_recall']:.3f}"
                + ("" if metrics["empty_clear"] is None else f" empty clear {metrics['empty_clear']:.3f}")
                + f"  {row['seconds']:.0f} s",
                err=True,
            )
        over = cfg.max_minutes is not None and (time.monotonic() - t_start) / 60.0 >= cfg.max_minutes
        if dist.agree(over):
            if dist.main:
                click.echo(f"stopping after epoch {epoch}: {cfg.max_minutes} min budget reached", err=True)
            break
    dist.close()
    return rows
