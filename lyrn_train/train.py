"""``lyrn train``: train a LyRN network (paper IV-C) on one or more datasets into ``OUT`` (``log.jsonl``,
``last.pt``, ``best.pt``), continuing (``--resume``) or starting over (``--overwrite``) a run already there.

The parts, whose public names are importable from here: ``train_config`` (``TrainConfig``: every default
of a run), ``checkpoints`` (the checkpoint dict, its loaders, ``CheckpointError`` and the model a run
starts from) and ``train_loop`` (``train``: the epochs, exact resume and data parallel).
"""

from __future__ import annotations

import os
from dataclasses import fields
from pathlib import Path

import click

from lyrn_train.checkpoints import (
    CHECKPOINT_FORMAT,
    RESUME_KEYS,
    CheckpointError,
    build_model,
    load_model,
    load_weights,
    make_checkpoint,
    read_checkpoint,
    versions,
)
from lyrn_train.loss import LossConfig
from lyrn_train.presets import IOC_HEADS
from lyrn_train.train_config import PRECISIONS, TRAINABLE, TrainConfig
from lyrn_train.train_loop import _step, best_criterion, epoch_batches, train, train_epoch  # noqa: F401 (_step: tests/train/ddp_step.py)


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
    "--lambda-hardneg",
    type=click.FloatRange(0),
    default=None,
    help=f"Weight of the hard-negative term: no-object cells predicted above IoC {LossConfig.hardneg_margin} "
    "weigh as object cells (lyrn_train.loss; for data with empty scenes and look-alikes) "
    f"[default: {_default('lambda_hardneg')}].",
)
@click.option(
    "--distill",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="A frozen teacher (checkpoint or exported .onnx) whose V and u the object cells are pulled "
    "towards (needs --lambda-distill > 0): a fine-tune that trains the trunk for the IoC keeps the "
    "teacher's control field.",
)
@click.option(
    "--lambda-distill",
    type=click.FloatRange(0),
    default=None,
    help=f"Weight of the teacher term (x lambda_V and lambda_u; lyrn_train.loss) "
    f"[default: {_default('lambda_distill')}].",
)
@click.option(
    "--trainable",
    type=click.Choice(TRAINABLE),
    default=None,
    help="What the run trains: every weight, or only the IoC head (branch and tower) of the --init model "
    f"(the rest frozen in eval mode: V and u stay the init's) [default: {_default('trainable')}].",
)
@click.option(
    "--ioc-head",
    type=click.Choice(IOC_HEADS),
    default=None,
    help="The IoC head (lyrn_train.presets.Preset.ioc_head): an --init with another kind gives every other "
    "weight and a fresh head [default: the preset's, or the --init's].",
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
        was = ck["config"]["train"].get("trainable", "all")
        if given.get("trainable", was) != was:
            raise click.UsageError(
                f"--resume: the run in {out} trains {was!r}; --trainable {given['trainable']} needs a new "
                "--out (its optimiser holds other weights)"
            )
        try:
            cfg = TrainConfig(**{**ck["config"]["train"], **given, "out": out})
        except ValueError as e:
            raise click.UsageError(str(e)) from None
        except TypeError as e:  # a field this lyrn's TrainConfig lacks
            raise CheckpointError(
                f"--resume: the training config in {last} (lyrn {ck.get('version', '?')}) does not fit this "
                f"lyrn's TrainConfig ({e})"
            ) from None
    else:
        if "data" not in given:
            raise click.UsageError("--data is required (unless --resume)")
        try:
            cfg = TrainConfig(**given, out=out)
        except ValueError as e:
            raise click.UsageError(str(e)) from None
    Path(out).mkdir(parents=True, exist_ok=True)
    if overwrite:
        for p in held:
            p.unlink(missing_ok=True)  # every rank of a distributed run gets here
    rows = train(cfg, resume=resume)
    if int(os.environ.get("RANK", "0")) == 0:
        click.echo(checkpoint_report(Path(out), rows, cfg.trainable))


RUN_FILES = ("log.jsonl", "last.pt", "best.pt")


def run_files(out: str | os.PathLike) -> list[Path]:
    """The files of a training run already in ``out`` (``RUN_FILES`` that exist)."""
    return [Path(out) / n for n in RUN_FILES if (Path(out) / n).exists()]


def checkpoint_report(out: Path, rows: list[dict], trainable: str = "all") -> str:
    """Where the checkpoints and the log are, with the epoch and the validation figure ``best.pt`` was
    chosen by (``train_loop.best_criterion``: the V and u score, or an IoC-only run's IoC error)."""
    best = [r for r in rows if r.get("best")]
    what = "val score" if trainable == "all" else "val IoC MAE"
    if not best:
        return f"checkpoints: {out / 'best.pt'}, {out / 'last.pt'}; log: {out / 'log.jsonl'}"
    about = f" (epoch {best[-1]['epoch']}, {what} {best_criterion(best[-1]['val'], trainable):.4f})"
    return f"checkpoints: {out / 'best.pt'}{about}, {out / 'last.pt'}; log: {out / 'log.jsonl'}"


__all__ = [
    "CHECKPOINT_FORMAT",
    "PRECISIONS",
    "RESUME_KEYS",
    "RUN_FILES",
    "CheckpointError",
    "TrainConfig",
    "build_model",
    "checkpoint_report",
    "epoch_batches",
    "load_model",
    "load_weights",
    "make_checkpoint",
    "read_checkpoint",
    "run_files",
    "train",
    "train_cmd",
    "train_epoch",
    "versions",
]
