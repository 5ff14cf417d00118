"""Training the pose baseline (``pose_network.PoseNet``) on a ``lyrn datagen --pose-labels`` dataset:
Adam, batch 64, lr ``lr`` and x0.1 for the last third of the epochs, LyRN's augmentation (``augment``:
the same affine and colour draws, the control points warped with the image), the loss of
``pose_loss``. Outputs in ``OUT``: ``log.jsonl`` (one line per epoch: train loss terms, validation
keypoint error in px and confidence loss, lr, seconds), ``last.pt`` and ``best.pt`` (lowest validation
mean keypoint error), each written atomically every epoch; ``--resume`` continues after the last finished
epoch (the randomness of epoch e comes from ``default_rng([seed, e])``)."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from lyrn_train.augment import Augment
from lyrn_train.checkpoints import CheckpointError, _first_line, versions
from lyrn_train.dataset_format import (
    SPLITS,
    DatasetError,
    _read,
    check_shard_header,
    read_manifest,
    shard_header,
)
from lyrn_train.pose_network import PoseNet
from lyrn_train.pose_targets import PoseTargetConfig, pose_targets, warp_keypoints
from lyrn_train.presets import get_preset

CHECKPOINT_KIND = "pose"


# ----------------------------------------------------------------------------- data
class PoseDataset:
    """One split of one or more pose-labelled dataset folders in memory: ``image`` (N, I, I, 3) uint8 RGB,
    ``keypoints`` (N, K, 9, 2) input px, ``T_base_mug`` (N, K, 4, 4) (NaN rows: no instance)."""

    KEYS = ("image", "keypoints", "T_base_mug")

    def __init__(self, folders, split: str = "train", max_samples: int | None = None):
        folders = [folders] if isinstance(folders, (str, Path)) else list(folders)
        self.manifest = read_manifest(folders[0])
        self.input_size, self.grid = int(self.manifest["input_size"]), int(self.manifest["grid"])
        parts = {k: [] for k in self.KEYS}
        for folder in folders:
            m = read_manifest(folder)
            if (int(m["input_size"]), int(m["grid"])) != (self.input_size, self.grid):
                raise DatasetError(f"{folder}: input size / grid differ from {folders[0]}'s")
            for sh in m["shards"]:
                path = Path(folder) / sh["name"]
                header = shard_header(path)
                check_shard_header(path, header, sh["n"], self.input_size, self.grid)
                if "keypoints" not in header:
                    raise DatasetError(
                        f"shard {path} has no pose labels (generate with 'lyrn datagen --pose-labels')"
                    )
                with np.load(path, allow_pickle=False) as z:
                    keep = np.flatnonzero(_read(z, path, "split") == SPLITS[split])
                    for k in self.KEYS:
                        parts[k].append(_read(z, path, k, keep))
        self.arrays = {k: np.concatenate(v) for k, v in parts.items()}
        if max_samples is not None:
            self.arrays = {k: v[:max_samples] for k, v in self.arrays.items()}
        if len(self) == 0:
            raise DatasetError(f"{folders} hold no {split!r} samples")

    def __len__(self) -> int:
        return len(self.arrays["image"])


def image_tensor(images: np.ndarray) -> torch.Tensor:
    """(B, I, I, 3) uint8 RGB -> (B, 3, I, I) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))).float().div_(255.0)


# ----------------------------------------------------------------------------- loss
@dataclass(frozen=True)
class PoseLossConfig:
    w_conf: float = 1.0
    w_kp: float = 1.0
    kp_beta: float = 0.1  # cells, the smooth-L1 knee of the keypoint term


def pose_loss(logits, offsets, conf_t, off_t, mask, cfg: PoseLossConfig = PoseLossConfig()) -> tuple:
    """(total, terms): BCE of the confidence against its soft target, summed over cells per image
    (normalised by the 9 cells a mug regresses from), plus the mean smooth-L1 of the regressing cells'
    offsets (cells)."""
    B = logits.shape[0]
    conf = F.binary_cross_entropy_with_logits(logits, conf_t, reduction="sum") / (9.0 * B)
    if mask.any():
        kp = F.smooth_l1_loss(offsets[mask], off_t[mask], beta=cfg.kp_beta)
    else:
        kp = offsets.sum() * 0.0
    total = cfg.w_conf * conf + cfg.w_kp * kp
    return total, {"conf": float(conf.detach()), "kp": float(kp.detach())}


# ----------------------------------------------------------------------------- training
@dataclass(frozen=True)
class PoseTrainConfig:
    data: tuple = ()
    preset: str = "edge"
    epochs: int = 3  # exports/pbvs-pose.onnx: 3 (ADD-S 96.5 % at 12 mm after the first already)
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0
    augment: bool = True
    init: str | None = None  # a LyRN ONNX file (or checkpoint) whose backbone and FPN start the network
    threads: int = 2
    max_samples: int | None = None
    targets: PoseTargetConfig = PoseTargetConfig()
    loss: PoseLossConfig = PoseLossConfig()

    def lr_at(self, epoch: int) -> float:
        """The step schedule: ``lr``, then x0.1 over the last third of the epochs (none below 3 epochs)."""
        return self.lr * (0.1 if self.epochs >= 3 and epoch >= self.epochs - self.epochs // 3 else 1.0)


def _batch(ds: PoseDataset, rows: np.ndarray, cfg: PoseTrainConfig, aug: Augment | None, rng):
    img, kp = ds.arrays["image"][rows], ds.arrays["keypoints"][rows]
    x = None
    if aug is not None:
        draw = aug.draw(rng, len(rows), ds.input_size)
        img = np.stack([_warp(im, A, ds.input_size) for im, A in zip(img, draw.affine, strict=True)])
        kp = warp_keypoints(kp, draw.affine)
        x = aug.apply_colour(image_tensor(img), draw.colour)
    x = image_tensor(img) if x is None else x
    conf, off, mask = pose_targets(kp, ds.input_size, ds.grid, cfg.targets)
    return x, torch.from_numpy(conf), torch.from_numpy(off), torch.from_numpy(mask)


def _warp(image: np.ndarray, A: np.ndarray, size: int) -> np.ndarray:
    import cv2

    return cv2.warpAffine(image, A, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def validate(model: PoseNet, ds: PoseDataset, cfg: PoseTrainConfig, batch: int = 128) -> dict:
    """Validation loss terms and the mean / median error (px) of the 9 points averaged over the 3x3 block
    around the centroid's cell (what the runtime reads), over instances."""
    from lyrn_runtime.pose_decode import average_keypoints

    model.eval()
    errs, conf_sum, n = [], 0.0, 0
    with torch.no_grad():
        for i in range(0, len(ds), batch):
            rows = np.arange(i, min(i + batch, len(ds)))
            x, conf_t, off_t, mask = _batch(ds, rows, cfg, None, None)
            logits, off = model.raw(x)
            _, terms = pose_loss(logits, off, conf_t, off_t, mask, cfg.loss)
            conf_sum, n = conf_sum + terms["conf"] * len(rows), n + len(rows)
            conf, kp = model.decode(logits, off)
            for b, r in enumerate(rows):
                for true in ds.arrays["keypoints"][r]:
                    if np.all(np.isfinite(true)):
                        est = average_keypoints(conf[b].numpy(), kp[b].numpy(), true[8], ds.input_size)
                        errs.append(float(np.mean(np.linalg.norm(est - true, axis=1))))
    model.train()
    e = np.array(errs) if errs else np.array([np.nan])
    return {"kp_px_mean": float(e.mean()), "kp_px_median": float(np.median(e)), "conf": conf_sum / max(n, 1)}


def build(cfg: PoseTrainConfig) -> PoseNet:
    torch.manual_seed(cfg.seed)
    model = PoseNet(get_preset(cfg.preset))
    if cfg.init:
        from lyrn_train.pose_network import init_from_lyrn

        if init_from_lyrn(model, _lyrn_state(cfg.init)) == 0:
            raise CheckpointError(f"--init {cfg.init}: no backbone or FPN tensor fits preset {cfg.preset!r}")
    return model


def _lyrn_state(path: str) -> dict:
    if str(path).endswith(".onnx"):
        from lyrn_train.onnx_import import OnnxImportError, model_from_onnx

        try:
            return model_from_onnx(path).state_dict()
        except OnnxImportError as e:
            raise CheckpointError(f"--init {path}: {e}") from None
    from lyrn_train.train import load_model

    return load_model(path)[0].state_dict()


def _config_dict(cfg: PoseTrainConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg), default=str))


def train(cfg: PoseTrainConfig, out: str | Path, resume: bool = False, progress=None) -> dict:
    """Train, writing ``OUT``'s files (module doc); returns the last log row."""
    from lyrn_train.network import save_checkpoint

    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    train_ds = PoseDataset(cfg.data, "train", cfg.max_samples)
    val_ds = PoseDataset(cfg.data, "val", None if cfg.max_samples is None else max(16, cfg.max_samples // 9))
    preset = get_preset(cfg.preset)
    if (preset.input_size, preset.grid) != (train_ds.input_size, train_ds.grid):
        raise DatasetError(f"{cfg.data[0]} has input size {train_ds.input_size}, grid {train_ds.grid}; "
                           f"preset {cfg.preset!r} needs {preset.input_size}, {preset.grid} (give --preset)")
    model = build(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start, best = 0, float("inf")
    if resume and (out / "last.pt").is_file():
        ck = load_pose_checkpoint(out / "last.pt", same_as=cfg)[1]
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        start, best = int(ck["epoch"]) + 1, float(ck["best"])
    _keep_log_rows(out / "log.jsonl", start)  # a fresh run or a resume: no rows of epochs it runs again
    aug = Augment() if cfg.augment else None
    row = {}
    for epoch in range(start, cfg.epochs):
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = cfg.lr_at(epoch)
        rng = np.random.default_rng([cfg.seed, epoch])
        order = rng.permutation(len(train_ds))
        sums, steps = {"conf": 0.0, "kp": 0.0}, 0
        batches = [np.sort(order[i : i + cfg.batch_size]) for i in range(0, len(order), cfg.batch_size)]
        batches = [b for b in batches if len(b) >= 2]
        for rows in batches if progress is None else progress(batches, f"epoch {epoch + 1}/{cfg.epochs}"):
            x, conf_t, off_t, mask = _batch(train_ds, rows, cfg, aug, rng)
            logits, off = model.raw(x)
            total, terms = pose_loss(logits, off, conf_t, off_t, mask, cfg.loss)
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            steps += 1
            for k in sums:
                sums[k] += terms[k]
        val = validate(model, val_ds, cfg)
        row = {
            "epoch": epoch,
            "lr": cfg.lr_at(epoch),
            **{f"train_{k}": v / max(steps, 1) for k, v in sums.items()},
            **{f"val_{k}": v for k, v in val.items()},
            "seconds": time.perf_counter() - t0,
        }
        best_now = val["kp_px_mean"] < best
        best = min(best, val["kp_px_mean"])
        ck = {
            "version": versions()["lyrn"],
            "kind": CHECKPOINT_KIND,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "epoch": epoch,
            "best": best,
            "config": _config_dict(cfg),
            "preset": get_preset(cfg.preset).to_dict(),
            "dataset": {k: train_ds.manifest.get(k) for k in ("crop", "full_size", "input_size", "grid")},
        }
        save_checkpoint(out / "last.pt", ck)
        if best_now:
            save_checkpoint(out / "best.pt", {k: v for k, v in ck.items() if k != "optimizer"})
        with open(out / "log.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
    return row


#: config fields a resumed run may change (how long and how fast it runs, not what it trains)
RESUME_MAY_CHANGE = ("epochs", "threads")


def _keep_log_rows(path: Path, start: int) -> None:
    if path.is_file():
        rows = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["epoch"] < start]
        path.write_text("".join(r + "\n" for r in rows))


def load_pose_checkpoint(path: str | Path, same_as: PoseTrainConfig | None = None) -> tuple[PoseNet, dict]:
    """(the network in eval mode, the checkpoint) of a ``best.pt`` / ``last.pt`` written by ``train``;
    ``same_as``: refuse a checkpoint trained with another config (``RESUME_MAY_CHANGE`` aside)."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"cannot read pose checkpoint {path}: {_first_line(e)}") from None
    if not isinstance(ck, dict) or ck.get("kind") != CHECKPOINT_KIND:
        raise CheckpointError(f"{path} is not a pose checkpoint (written by 'lyrn pose train')")
    if same_as is not None:
        now, then = _config_dict(same_as), ck.get("config") or {}
        differ = sorted(k for k in now if k not in RESUME_MAY_CHANGE and now[k] != then.get(k))
        if differ:
            raise CheckpointError(f"{path} was trained with other {differ}: resume with the same options, "
                                  "or train into a new --out")
    model = PoseNet(get_preset(ck["config"]["preset"]))
    model.load_state_dict(ck["model"])
    return model.eval(), ck
