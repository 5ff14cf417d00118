"""Model/data presets in one place: input size, output grid and network width.

Geometry: the camera's 768x768 workspace crop is resized to ``input_size``; the grid has
``grid`` x ``grid`` cells, so one cell covers ``768 / grid`` crop pixels. The runtime keeps only cells
with IoC > 0.6, so every mug must cover at least one full cell: its projected 3D box must be at least
two cells wide. With the shipped camera the smallest mug box over the workspace is ~107 crop px, so
cells must be <= ~53 crop px (grid >= 15). ``tests/train/test_presets.py`` checks this on sampled scenes.

- ``paper``: the published model: 416x416 input, 13x13 grid (stride 32), full ResNet18, C = 256.
  Cells of 59 crop px: with *this* camera a few far mugs fall under two cells; the paper's lab camera
  was closer. For users with a GPU.
- ``edge``: 128x128 input, 16x16 grid (stride 8, 48 crop px cells), half-width ResNet18, C = 128:
  every mug covers >= 2.3 cells; ~2 ms inference on 2 CPU cores. Kinematic head (see ``Preset``).
- ``tiny``: for tests only (64x64, 8x8 grid, a very narrow network).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

IOC_HEADS = ("linear", "conv", "tower")  # Preset.ioc_head
#: the exported model's metadata key of a non-linear IoC head; absent: linear (every earlier model)
IOC_HEAD_KEY = "lyrn.ioc_head"


@dataclass(frozen=True)
class Preset:
    name: str
    input_size: int  # px, network input (square)
    grid: int  # S, output cells per side
    widths: tuple  # channels of conv2..conv5 (ResNet18: 64, 128, 256, 512)
    fpn_channels: int  # C of the feature pyramid
    head_hidden: int  # width of the 1x1 regression head
    coordconv: bool = True
    #: Analytic UR5 kinematics in the head (``lyrn_train.kinematic_layer``): the joint embedding sees
    #: the TCP pose besides [sin q, cos q], and u = M(q) w with M the damped pseudo-inverse of the TCP
    #: Jacobian and w a predicted base-frame TCP twist. False: the paper's plain tiled-q head.
    kinematic_head: bool = False
    #: The IoC read-out (``IOC_HEADS``): ``linear``, the paper's 1x1 convolution on the shared trunk (after
    #: the joint angles are mixed in); ``conv``, a head of its own on the joint-independent embedding: a 3x3
    #: convolution (each cell sees its neighbours: a handle, a rim) with ``head_hidden / 2`` channels,
    #: ReLU, 1x1. With ``--trainable ioc`` it learns presence on a frozen model whose V and u stay as
    #: they are; a linear read-out of the trunk could not learn absence (docs/experiments.md, ioc1).
    #: ``tower``: the same 3x3 head on image features of its own: ResNet layers 2-4 at half the backbone's
    #: widths and an FPN of half its channels (``ioc_tower_widths``) on the shared stem (conv1 and
    #: layer1), so presence and look-alikes are learnt by weights that V and u do not depend on
    #: (a frozen trunk's embedding does not separate look-alikes, docs/experiments.md, iocconv2).
    ioc_head: str = "linear"

    def __post_init__(self):
        if self.ioc_head not in IOC_HEADS:
            raise ValueError(f"ioc_head must be one of {IOC_HEADS}, got {self.ioc_head!r}")
        if self.input_size % self.grid:
            raise ValueError(f"input_size {self.input_size} must be a multiple of grid {self.grid}")
        stride = self.input_size // self.grid
        if stride not in (8, 16, 32):
            raise ValueError(f"input_size / grid must be a pyramid stride (8, 16, 32), got {stride}")

    @property
    def stride(self) -> int:
        return self.input_size // self.grid

    @property
    def ioc_tower_widths(self) -> tuple:
        """(layer2, layer3, layer4, FPN channels) of the ``tower`` IoC head: half the backbone's."""
        w = tuple(int(v) for v in self.widths)
        return (max(w[1] // 2, 1), max(w[2] // 2, 1), max(w[3] // 2, 1), max(self.fpn_channels // 2, 1))

    def to_dict(self) -> dict:
        """The fields; ``ioc_head`` only when it is not ``linear`` (the dict of every earlier preset)."""
        d = asdict(self)
        if d["ioc_head"] == "linear":
            del d["ioc_head"]
        return d


PRESETS = {
    "tiny": Preset(
        "tiny",
        input_size=64,
        grid=8,
        widths=(8, 16, 32, 64),
        fpn_channels=32,
        head_hidden=32,
        kinematic_head=True,
    ),
    "edge": Preset(
        "edge",
        input_size=128,
        grid=16,
        widths=(32, 64, 128, 256),
        fpn_channels=128,
        head_hidden=128,
        kinematic_head=True,
    ),
    "paper": Preset(
        "paper",
        input_size=416,
        grid=13,
        widths=(64, 128, 256, 512),
        fpn_channels=256,
        head_hidden=256,
        coordconv=False,
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
