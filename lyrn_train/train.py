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
import os
import platform
import time
import zipfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import click
import numpy as np
import torch

from lyrn_runtime.errors import LyrnError
from lyrn_train.dataset import Augment, LyrnDataset
from lyrn_train.distributed import Dist
from lyrn_train.evaluate import offline_metrics
from lyrn_train.loss import LossConfig, TrainStep, cell_counts, delta_schedule, lyrn_loss
from lyrn_train.network import LyrnNet, load_pretrained_backbone, preset_from_dict, save_checkpoint
from lyrn_train.presets import get_preset

#: layout of the checkpoint dict ``make_checkpoint`` builds; a file without ``format`` is format 1, and a
#: loader refuses a newer format than it knows
CHECKPOINT_FORMAT = 1
RESUME_KEYS = ("model", "optimizer", "epoch", "step", "best_score", "config")
PRECISIONS = ("auto", "fp32", "bf16")


@dataclass
class TrainConfig:
    preset: str = "edge"
    data: str | tuple = ""  # dataset folder, or several (concatenated, e.g. offline + ``lyrn dagger`` data)
    out: str = ""  # output folder
    epochs: int = 30
    batch_size: int = 64
    lr: float = 1e-3
    lr_step_epochs: int = 15  # lr *= lr_gamma every this many epochs
    lr_gamma: float = 0.1
    lambda_diff: float = LossConfig.lambda_diff  # 0: vanilla regression baseline
    seed: int = 0
    threads: int = 2  # torch CPU threads
    device: str = "cpu"  # "cpu" or "cuda" / "cuda:N"
    precision: str = "auto"  # of the image path: one of PRECISIONS (auto: bf16 on a CUDA device that has it)
    augment: bool = True
    max_minutes: float | None = None  # stop after the epoch that crosses this wall time
    max_samples_per_epoch: int | None = None
    val_max_samples: int | None = None  # evaluate on the first N validation samples only
    pretrained: str | None = None  # local torchvision resnet18 state dict
    init: str | None = None  # checkpoint (or exported .onnx) whose weights start this run; a fresh optimiser
    # An .onnx init has its batch norms folded into the convolutions (lyrn_train/onnx_import.py); their
    # statistics are re-estimated on this many training samples (no augmentation) before the first step.
    bn_recalibration_samples: int = 512

    def __post_init__(self):
        get_preset(self.preset)
        if isinstance(self.data, (list, tuple)):
            self.data = str(self.data[0]) if len(self.data) == 1 else tuple(str(d) for d in self.data)
        if self.init is not None and self.pretrained is not None:
            raise ValueError("TrainConfig: give init (a lyrn checkpoint) or pretrained (a backbone), "
                             "not both")
        positive = {
            "epochs": self.epochs,
            "batch_size": self.batch_size,
            "lr": self.lr,
            "lr_step_epochs": self.lr_step_epochs,
            "lr_gamma": self.lr_gamma,
            "threads": self.threads,
            "bn_recalibration_samples": self.bn_recalibration_samples,
        }
        for name, v in positive.items():
            if not v > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {v}")
        for name in ("max_minutes", "max_samples_per_epoch", "val_max_samples"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0 or None, got {v}")
        if self.batch_size < 2:
            raise ValueError(f"TrainConfig.batch_size must be >= 2 (batch norm), got {self.batch_size}")
        if not self.device.startswith(("cpu", "cuda")):
            raise ValueError(f"TrainConfig.device must be 'cpu' or 'cuda[:N]', got {self.device!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TrainConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        self.loss_config()  # validates lambda_diff

    def loss_config(self) -> LossConfig:
        return LossConfig(lambda_diff=self.lambda_diff)

    def lr_at(self, epoch: int) -> float:
        return self.lr * self.lr_gamma ** (epoch // self.lr_step_epochs)

    def autocast_dtype(self, device: torch.device) -> torch.dtype | None:
        """The image path's autocast type on ``device`` (None: float32)."""
        if self.precision == "bf16":
            return torch.bfloat16
        if self.precision == "auto" and device.type == "cuda" and torch.cuda.is_bf16_supported():
            return torch.bfloat16
        return None


# ----------------------------------------------------------------------------- helpers
def versions() -> dict:
    from lyrn_runtime import __version__

    return {
        "lyrn": __version__,
        "torch": str(torch.__version__),
        "numpy": str(np.__version__),
        "python": platform.python_version(),
    }


# ----------------------------------------------------------------------------- checkpoints (loading)
class CheckpointError(LyrnError, ValueError):
    """A checkpoint file that is missing, unreadable, not a lyrn checkpoint or of a format or network this
    lyrn does not know (the message names the file and the problem)."""


def _first_line(e: BaseException, limit: int = 160) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:limit] if text else ''}".rstrip(": ")


def read_checkpoint(path: str | os.PathLike, map_location="cpu", require: tuple = ("model",)) -> dict:
    """The checkpoint dict at ``path`` (``torch.load(weights_only=True)``), checked to be a lyrn checkpoint:
    a dict with ``config.preset`` and the keys ``require``, of a format this lyrn reads. Any failure is a
    ``CheckpointError`` naming the file and the problem."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} is not a file")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch.load fails with many types (RuntimeError, UnpicklingError, EOFError, ...)
        why = (
            "not a zip archive: truncated, empty or another kind of file"
            if not zipfile.is_zipfile(path)
            else f"torch cannot read it as a checkpoint ({_first_line(e)})"
        )
        raise CheckpointError(f"checkpoint {path} cannot be loaded: {why}") from None
    config = ck.get("config") if isinstance(ck, dict) else None
    preset = config.get("preset") if isinstance(config, dict) else None
    if not isinstance(preset, dict) or not isinstance(ck.get("model"), dict):
        raise CheckpointError(
            f"{path} is not a lyrn checkpoint (a dict with 'model' weights and 'config.preset'); a "
            f"torchvision backbone state dict goes to --pretrained"
        )
    fmt = ck.get("format", 1)
    if not isinstance(fmt, int) or not 1 <= fmt <= CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {path} has format {fmt!r} (written by lyrn {ck.get('version', '?')}); this lyrn "
            f"reads formats 1 to {CHECKPOINT_FORMAT}"
        )
    missing = [k for k in require if k not in ck]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {missing} (written by lyrn {ck.get('version', '?')})")
    return ck


def load_weights(model: LyrnNet, ck: dict, path: str | os.PathLike) -> LyrnNet:
    """``model.load_state_dict(ck["model"])``; a mismatch (another network version) is a
    ``CheckpointError`` naming the file."""
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise CheckpointError(
            f"checkpoint {path} (lyrn {ck.get('version', '?')}) does not fit this lyrn's "
            f"{model.preset.name!r} network: {' '.join(str(e).split())[:400]}"
        ) from None
    return model


def load_model(path: str | os.PathLike, map_location="cpu") -> tuple[LyrnNet, dict]:
    """(model in eval mode, checkpoint dict) of the checkpoint at ``path``, the network rebuilt from its
    ``config.preset``; every failure is a ``CheckpointError`` naming the file."""
    ck = read_checkpoint(path, map_location)
    try:
        preset = preset_from_dict(ck["config"]["preset"])
    except (TypeError, KeyError, ValueError) as e:
        raise CheckpointError(
            f"checkpoint {path} (lyrn {ck.get('version', '?')}): its preset cannot be rebuilt by this lyrn "
            f"({_first_line(e)})"
        ) from None
    return load_weights(LyrnNet(preset), ck, path).eval(), ck


def build_model(cfg: TrainConfig) -> LyrnNet:
    torch.manual_seed(cfg.seed)
    model = LyrnNet(get_preset(cfg.preset))
    if cfg.init and str(cfg.init).endswith(".onnx"):
        from lyrn_train.onnx_import import OnnxImportError, model_from_onnx

        try:
            imported = model_from_onnx(cfg.init)
        except OnnxImportError as e:
            raise CheckpointError(str(e)) from None
        if imported.preset.to_dict() != model.preset.to_dict():
            raise CheckpointError(
                f"--init {cfg.init} holds a {imported.preset.name!r} model, not {cfg.preset!r}"
            )
        click.echo(f"init: weights of {cfg.init} (ONNX, parity-checked)", err=True)
        return imported.train()
    if cfg.init:
        ck = read_checkpoint(cfg.init)
        preset = ck["config"]["preset"]
        if preset != model.preset.to_dict():
            raise CheckpointError(
                f"--init {cfg.init} holds a {preset.get('name', '?')!r} model whose preset differs from "
                f"{cfg.preset!r} ({preset} against {model.preset.to_dict()})"
            )
        load_weights(model, ck, cfg.init)
        click.echo(f"init: weights of {cfg.init} (epoch {ck.get('epoch')})", err=True)
    if cfg.pretrained:
        rep = load_pretrained_backbone(model, cfg.pretrained)
        click.echo(
            f"pretrained {cfg.pretrained}: loaded {len(rep['loaded'])} tensors, missing "
            f"{len(rep['missing'])} (shape mismatch {len(rep['shape_mismatch'])}), unexpected "
            f"{rep['unexpected']}",
            err=True,
        )
    return model


def make_checkpoint(
    model, opt, cfg: TrainConfig, epoch: int, step: int, metrics: dict, best: float, manifest,
    extra_manifests=(),
):
    keep = ("version", "preset", "input_size", "grid", "seed", "n_scenes", "counts", "crop", "full_size",
            "clf", "config_digest")
    config = {
        "preset": model.preset.to_dict(),
        "train": asdict(cfg),
        "loss": asdict(cfg.loss_config()),
        "dataset": {k: manifest[k] for k in keep if k in manifest},
        "extra_datasets": [{k: m[k] for k in keep if k in m} for m in extra_manifests],
    }
    return {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "epoch": epoch,
        "step": step,
        "config": config,
        "format": CHECKPOINT_FORMAT,
        "version": versions()["lyrn"],
        "versions": versions(),
        "metrics": metrics,
        "best_score": best,
    }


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


def _step(step_fn, opt, batch: dict, loss_cfg: LossConfig, delta: float, dist: Dist) -> dict:
    """One optimiser step on this rank's part of a global batch; the global batch's loss terms."""
    out = step_fn(batch["image"], batch["q"], delta if loss_cfg.lambda_diff > 0 else None, batch["ioc"] > 0)
    counts = None if dist.world == 1 else dist.all_sum(cell_counts(batch))
    total, terms = lyrn_loss(out, batch, loss_cfg, delta, counts)
    opt.zero_grad(set_to_none=True)
    (total if dist.world == 1 else total * dist.world).backward()  # DDP averages the ranks' gradients
    opt.step()
    if dist.world == 1:
        return terms
    summed = dist.all_sum(torch.stack(list(terms.values())))
    return dict(zip(terms, summed, strict=True))


def train_epoch(step_fn, opt, ds: LyrnDataset, cfg: TrainConfig, epoch: int, dist: Dist, show: bool):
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
            terms = _step(step_fn, opt, batch, loss_cfg, delta, dist)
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
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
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
    if cfg.init and str(cfg.init).endswith(".onnx") and not resume:
        _recalibrate_from_data(model, train_ds, cfg, dist.device)
    step_fn = dist.wrap(TrainStep(model, cfg.autocast_dtype(dist.device)))
    rows = []
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.monotonic()
        for g in opt.param_groups:
            g["lr"] = cfg.lr_at(epoch)
        model.train()
        terms, n_steps, n_samples = train_epoch(
            step_fn, opt, train_ds, cfg, epoch, dist, show_progress and dist.main
        )
        step += n_steps
        t_train = time.monotonic() - t0
        if dist.main:
            metrics = offline_metrics(model, val_ds, batch_size=cfg.batch_size, device=dist.device)
            best_now = metrics["score"] < best
            best = min(best, metrics["score"])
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
                f"ioc P/R {metrics['ioc_precision']:.3f}/{metrics['ioc_recall']:.3f}  "
                f"{row['seconds']:.0f} s",
                err=True,
            )
        over = cfg.max_minutes is not None and (time.monotonic() - t_start) / 60.0 >= cfg.max_minutes
        if dist.agree(over):
            if dist.main:
                click.echo(f"stopping after epoch {epoch}: {cfg.max_minutes} min budget reached", err=True)
            break
    dist.close()
    return rows


# ----------------------------------------------------------------------------- CLI
def _default(name: str):
    return {f.name: f.default for f in fields(TrainConfig)}[name]


@click.command("train")
@click.option(
    "--preset",
    type=click.Choice(["tiny", "edge", "paper"]),
    default=None,
    help=f"Model preset (input size, grid, widths) [default: {_default('preset')}].",
)
@click.option(
    "--data",
    type=click.Path(file_okay=False),
    multiple=True,
    help="Dataset folder written by 'lyrn datagen' or 'lyrn dagger' (required unless --resume); repeat "
    "it to train on the union.",
)
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False),
    help="Output folder: log.jsonl, last.pt, best.pt.",
)
@click.option(
    "--epochs",
    type=click.IntRange(1),
    default=None,
    help=f"Total epochs (passes over the training split) [default: {_default('epochs')}].",
)
@click.option(
    "--lambda-diff",
    type=click.FloatRange(0),
    default=None,
    help=f"Weight of the differential loss L_diff (dimensionless); 0 = vanilla regression "
    f"[default: {_default('lambda_diff')}].",
)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue OUT/last.pt exactly (its config; the options given here override).",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Start over in an OUT that already holds a run (its log.jsonl, last.pt and best.pt are removed).",
)
@click.option(
    "--seed",
    type=int,
    default=None,
    help=f"Seed of init, order and augmentation [default: {_default('seed')}].",
)
@click.option(
    "--batch-size",
    type=click.IntRange(2),
    default=None,
    help=f"Samples per optimiser step [default: {_default('batch_size')}].",
)
@click.option(
    "--lr",
    type=click.FloatRange(0, min_open=True),
    default=None,
    help=f"Initial Adam learning rate [default: {_default('lr')}].",
)
@click.option(
    "--lr-step",
    "lr_step_epochs",
    type=click.IntRange(1),
    default=None,
    help=f"Epochs between lr x0.1 decays [default: {_default('lr_step_epochs')}].",
)
@click.option(
    "--threads",
    type=click.IntRange(1),
    default=None,
    help=f"torch CPU threads [default: {_default('threads')}].",
)
@click.option("--device", default=None, help=f"'cpu' or 'cuda[:N]' [default: {_default('device')}].")
@click.option(
    "--precision",
    type=click.Choice(PRECISIONS),
    default=None,
    help="Arithmetic of the image path (backbone, FPN): auto = bfloat16 autocast on a CUDA device that has "
    "it, float32 on the CPU; the head and L_diff are float32 always "
    f"[default: {_default('precision')}].",
)
@click.option(
    "--pretrained",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Local torchvision resnet18 state dict (.pth) for the backbone; nothing is downloaded.",
)
@click.option(
    "--init",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Start from this checkpoint's weights (fine-tuning, e.g. on DAgger data), or from an exported "
    "model (.onnx: the shipped file can be fine-tuned); a fresh optimiser.",
)
@click.option("--no-augment", is_flag=True, default=False, help="Disable the paper IV-C augmentation.")
@click.option(
    "--max-minutes",
    type=click.FloatRange(0, min_open=True),
    default=None,
    help="Wall-time budget, minutes: stop after the epoch that crosses it.",
)
@click.option(
    "--max-samples-per-epoch",
    type=click.IntRange(1),
    default=None,
    help="Train on at most N samples per epoch (a fresh random subset each epoch).",
)
@click.option(
    "--val-max-samples",
    type=click.IntRange(1),
    default=None,
    help="Evaluate each epoch on the first N validation samples only.",
)
def train_cmd(out, resume, overwrite, no_augment, **opts):
    """Train a LyRN network (paper IV-C) on a dataset; writes OUT/log.jsonl, OUT/last.pt, OUT/best.pt."""
    if resume and overwrite:
        raise click.UsageError("--resume continues the run in OUT, --overwrite starts over: give one")
    held = run_files(out)
    if held and not (resume or overwrite):
        raise click.UsageError(
            f"--out {out} already holds a run ({', '.join(p.name for p in held)}): give --resume to "
            "continue it, --overwrite to start over, or a new --out folder"
        )
    given = {k: v for k, v in opts.items() if v is not None and v != ()}
    if no_augment:
        given["augment"] = False
    if resume:
        last = Path(out) / "last.pt"
        if not last.exists():
            raise CheckpointError(f"--resume: {last} does not exist (no run to continue in {out})")
        ck = read_checkpoint(last, require=RESUME_KEYS)
        if not isinstance(ck["config"].get("train"), dict):
            raise CheckpointError(f"--resume: {last} holds no training config ('config.train')")
        try:
            cfg = TrainConfig(**{**ck["config"]["train"], **given, "out": out})
        except TypeError as e:  # a field this lyrn's TrainConfig lacks
            raise CheckpointError(
                f"--resume: the training config in {last} (lyrn {ck.get('version', '?')}) does not fit this "
                f"lyrn's TrainConfig ({e})"
            ) from None
    else:
        if "data" not in given:
            raise click.UsageError("--data is required (unless --resume)")
        cfg = TrainConfig(**given, out=out)
    Path(out).mkdir(parents=True, exist_ok=True)
    if overwrite:
        for p in held:
            p.unlink(missing_ok=True)  # every rank of a distributed run gets here
    rows = train(cfg, resume=resume)
    if int(os.environ.get("RANK", "0")) == 0:
        click.echo(checkpoint_report(Path(out), rows))


RUN_FILES = ("log.jsonl", "last.pt", "best.pt")


def run_files(out: str | os.PathLike) -> list[Path]:
    """The files of a training run already in ``out`` (``RUN_FILES`` that exist)."""
    return [Path(out) / n for n in RUN_FILES if (Path(out) / n).exists()]


def checkpoint_report(out: Path, rows: list[dict]) -> str:
    """Where the checkpoints and the log are, with the epoch and validation score of ``best.pt``."""
    best = [r for r in rows if r.get("best")]
    about = f" (epoch {best[-1]['epoch']}, val score {best[-1]['val']['score']:.4f})" if best else ""
    return f"checkpoints: {out / 'best.pt'}{about}, {out / 'last.pt'}; log: {out / 'log.jsonl'}"
