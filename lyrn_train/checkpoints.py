"""Training checkpoints: plain dicts (``make_checkpoint``: ``model`` and ``optimizer`` state, ``epoch``,
``step``, ``config``, ``format``, versions, metrics, ``best_score``; format in docs/DESIGN.md), written by
``network.save_checkpoint`` and loadable with ``torch.load(weights_only=True)``. ``read_checkpoint``,
``load_weights`` and ``load_model`` check what they read and raise a ``CheckpointError`` naming the file
and the problem; ``build_model`` is the network a run starts from (fresh, an ``init`` checkpoint or
exported ONNX file, or a ``pretrained`` backbone).
"""

from __future__ import annotations

import os
import platform
import zipfile
from dataclasses import asdict, replace
from pathlib import Path

import click
import numpy as np
import torch

from lyrn_runtime.errors import LyrnError
from lyrn_train.network import LyrnNet, load_pretrained_backbone, preset_from_dict
from lyrn_train.presets import get_preset
from lyrn_train.train_config import TrainConfig

#: layout of the checkpoint dict ``make_checkpoint`` builds; a file without ``format`` is format 1, and a
#: loader refuses a newer format than it knows
CHECKPOINT_FORMAT = 1
RESUME_KEYS = ("model", "optimizer", "epoch", "step", "best_score", "config")


def versions() -> dict:
    from lyrn_runtime import __version__

    return {
        "lyrn": __version__,
        "torch": str(torch.__version__),
        "numpy": str(np.__version__),
        "python": platform.python_version(),
    }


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
    """The network a run trains: ``cfg.preset`` (with ``cfg.ioc_head`` where given), from ``cfg.init``'s
    weights or ``cfg.pretrained``'s backbone. An init whose IoC head is of another kind gives every weight
    but its IoC branch, which starts fresh."""
    torch.manual_seed(cfg.seed)
    preset = get_preset(cfg.preset)
    if cfg.ioc_head is not None:
        preset = replace(preset, ioc_head=cfg.ioc_head)
    model = LyrnNet(preset)
    if cfg.init and str(cfg.init).endswith(".onnx"):
        imported = _import_onnx(cfg.init)
        if _body(imported.preset.to_dict()) != _body(model.preset.to_dict()):
            raise CheckpointError(
                f"--init {cfg.init} holds a {imported.preset.name!r} model, not {cfg.preset!r}"
            )
        click.echo(f"init: weights of {cfg.init} (ONNX, parity-checked)", err=True)
        if imported.preset.ioc_head == model.preset.ioc_head:
            return imported.train()
        _transplant(model, imported.state_dict(), cfg.init)
        return model
    if cfg.init:
        ck = read_checkpoint(cfg.init)
        given = ck["config"]["preset"]
        if _body(given) != _body(model.preset.to_dict()):
            raise CheckpointError(
                f"--init {cfg.init} holds a {given.get('name', '?')!r} model whose preset differs from "
                f"{cfg.preset!r} ({given} against {model.preset.to_dict()})"
            )
        if given.get("ioc_head", "linear") == model.preset.ioc_head:
            load_weights(model, ck, cfg.init)
        else:
            _transplant(model, ck["model"], cfg.init)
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


def load_teacher(path: str | os.PathLike, model: LyrnNet) -> LyrnNet:
    """The frozen teacher of ``TrainConfig.distill`` (a checkpoint, or an exported .onnx): eval mode, no
    gradients, of ``model``'s input size and grid (its IoC head may differ); a ``CheckpointError`` names
    the file otherwise."""
    teacher = _import_onnx(path) if str(path).endswith(".onnx") else load_model(path)[0]
    if _body(teacher.preset.to_dict()) != _body(model.preset.to_dict()):
        raise CheckpointError(f"--distill {path} holds a {teacher.preset.name!r} model whose preset differs "
                              f"from the trained one ({teacher.preset.to_dict()} against "
                              f"{model.preset.to_dict()})")
    for p in teacher.parameters():
        p.requires_grad_(False)
    return teacher.eval()


def _import_onnx(path) -> LyrnNet:
    """The network of an exported model (``onnx_import.model_from_onnx``); a ``CheckpointError`` otherwise."""
    from lyrn_train.onnx_import import OnnxImportError, model_from_onnx

    try:
        return model_from_onnx(path)
    except OnnxImportError as e:
        raise CheckpointError(str(e)) from None


def _body(preset: dict) -> dict:
    """A preset dict without its IoC head kind (what an init must match)."""
    return {k: v for k, v in preset.items() if k != "ioc_head"}


def _transplant(model: LyrnNet, state: dict, source) -> None:
    """Every weight of ``state`` but the IoC head's (branch and tower) into ``model`` (whose IoC head is
    of another kind)."""
    head = tuple(f"{n}." for n in LyrnNet.IOC_MODULES)
    body = {k: v for k, v in state.items() if not k.startswith(head)}
    missing, unexpected = model.load_state_dict(body, strict=False)
    missing = [k for k in missing if not k.startswith(head)]
    if missing or unexpected:
        raise CheckpointError(f"--init {source}: weights do not fit (missing {missing[:4]}, unexpected "
                              f"{unexpected[:4]})")
    click.echo(f"init: a fresh {model.preset.ioc_head} IoC head on the weights of {source}", err=True)


def vu_lambda_diff(cfg: TrainConfig) -> float:
    """The differential-constraint weight the run's V and u were trained with: its own ``lambda_diff``
    when it trains them (``trainable='all'``); an IoC-only run keeps its init's V and u, so its init's
    (an exported model's ``lyrn.lambda_diff``, a checkpoint's ``vu_lambda_diff``, else its loss's)."""
    if cfg.trainable == "all" or not cfg.init:
        return float(cfg.lambda_diff)
    init = str(cfg.init)
    if init.endswith(".onnx"):
        from lyrn_runtime.model_meta import read_props

        return float(read_props(Path(init).read_bytes()).get("lyrn.lambda_diff", 0.0))
    config = read_checkpoint(init)["config"]
    return float(config.get("vu_lambda_diff", (config.get("loss") or {}).get("lambda_diff", 0.0)))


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
        "vu_lambda_diff": vu_lambda_diff(cfg),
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

