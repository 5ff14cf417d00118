"""The config of a training run (``lyrn train``): ``TrainConfig``, every default of a run in one block,
validated on construction, with the lr schedule and the image path's autocast type; ``PRECISIONS``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from lyrn_train.loss import LossConfig
from lyrn_train.presets import IOC_HEADS, get_preset

PRECISIONS = ("auto", "fp32", "bf16")
#: ``TrainConfig.trainable``: every weight, or only the IoC head (``LyrnNet.ioc_branch``, and ``ioc_tower``
#: where the preset has one) with the rest frozen in eval mode, so that V and u stay the init's exactly
TRAINABLE = ("all", "ioc")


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
    lambda_hardneg: float = LossConfig.lambda_hardneg  # false-positive IoC cells (lyrn_train.loss); 0: paper
    trainable: str = "all"  # one of TRAINABLE
    # A frozen teacher (checkpoint or exported .onnx) whose V and u the object cells are pulled towards,
    # with weight lambda_distill (lyrn_train.loss, L_distill); None: no teacher.
    distill: str | None = None
    lambda_distill: float = LossConfig.lambda_distill
    distill_sha256: str = ""  # the teacher file's sha256, pinned by the first run; a resume checks it
    ioc_head: str | None = None  # presets.IOC_HEADS: the IoC head to train (None: the preset's or init's)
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
        if self.ioc_head is not None and self.ioc_head not in IOC_HEADS:
            raise ValueError(f"TrainConfig.ioc_head must be one of {IOC_HEADS} or None, got "
                             f"{self.ioc_head!r}")
        if self.trainable not in TRAINABLE:
            raise ValueError(f"TrainConfig.trainable must be one of {TRAINABLE}, got {self.trainable!r}")
        if self.trainable != "all" and not self.init:
            raise ValueError("TrainConfig.trainable='ioc' trains the IoC branch of a trained model: "
                             "give init")
        if (self.lambda_distill > 0) != bool(self.distill):
            raise ValueError("TrainConfig: distill (a teacher model) and lambda_distill > 0 go together, got "
                             f"distill={self.distill!r}, lambda_distill={self.lambda_distill}")
        if self.distill and self.trainable != "all":
            raise ValueError("TrainConfig: a teacher keeps V and u of a run that trains them "
                             "(trainable='all'); an IoC-only run keeps them exactly without one")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TrainConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        self.loss_config()  # validates the loss weights

    def loss_config(self) -> LossConfig:
        """The loss; an IoC-only fine-tune skips the Siamese pass (none of its gradient reaches the IoC)."""
        lambda_diff = self.lambda_diff if self.trainable == "all" else 0.0
        return LossConfig(lambda_diff=lambda_diff, lambda_hardneg=self.lambda_hardneg,
                          lambda_distill=self.lambda_distill)

    def lr_at(self, epoch: int) -> float:
        return self.lr * self.lr_gamma ** (epoch // self.lr_step_epochs)

    def autocast_dtype(self, device: torch.device) -> torch.dtype | None:
        """The image path's autocast type on ``device`` (None: float32)."""
        if self.precision == "bf16":
            return torch.bfloat16
        if self.precision == "auto" and device.type == "cuda" and torch.cuda.is_bf16_supported():
            return torch.bfloat16
        return None

