"""The data generation's config: ``DatagenConfig`` with its rollout (``RolloutConfig``), the named
option sets ``PROFILES`` (``lyrn datagen --profile``), and ``ShardedConfig``, what the dataset writer
(``dataset_writer``) needs of any sharded config (``DatagenConfig``, ``dagger.DaggerConfig``): instance
and shard counts, the JSON form and its digest.

Scene and image options (``DatagenConfig``; all off by default, ``PROFILES["robust"]`` sets them for the
robust model), each drawn from a seed stream of its own so that the main stream, and with it every
sample of a config that leaves them off, stays as it is:

- ``empty_fraction``: scenes without a mug (every IoC 0, owner -1, V/u NaN, ``followed`` -1); the arm
  rolls out towards a mug pose in the workspace that holds none, so its poses are those of a reach.
- ``lookalike_prob`` / ``lookalikes``: look-alikes (``lyrn_runtime.sim.distractors``, the family of the
  ``lookalikes`` shift) in a share of the scenes, beside the mugs or anywhere in the workspace; never
  targets: IoC 0 on their cells unless a mug covers them.
- ``scene``: the simulator's ``SceneConfig``: randomisation ranges (light, colours), ``noise_textures``,
  and ``camera_perturb_pos`` / ``camera_perturb_rot``, which move the camera the frames are rendered from
  while the crop, the intrinsics and the labels stay the calibration's. ``ioc_view`` says whether the IoC
  boxes follow the rendering camera (``render``: the cells where the mugs are seen) or the calibration;
  V, u and T_base_goal are base-frame labels either way.
- ``occluders`` / ``sensor``: an occluder, then blur, noise and JPEG on the network image
  (``lyrn_train.degrade``); the labels do not change.
- ``near_miss``: a share of the samples rolled out towards a goal beside the followed mug
  (``lyrn_train.near_miss``): the gripper beside a mug, labelled with the real mugs.

Options enter the config digest only when set (``ShardedConfig.DIGEST_WHEN_SET``), and the manifest's
``config`` records all of them; the per-sample records they add are ``dataset_writer.OPTIONAL_KEYS``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass

import numpy as np

from lyrn_runtime.sim.distractors import LookalikeConfig
from lyrn_runtime.sim.scene_config import SceneConfig
from lyrn_train.degrade import OccluderConfig, SensorConfig
from lyrn_train.near_miss import NearMissConfig
from lyrn_train.presets import get_preset
from lyrn_train.sampling import StartPoseConfig

IOC_VIEWS = ("calibration", "render")  # DatagenConfig.ioc_view


@dataclass(frozen=True)
class RolloutConfig:
    """Kinematic cLf rollout that places a sample between its start pose and a goal."""

    dt: float = 0.05  # s, Euler step
    gain: float = 1.0  # on u (rad/s per unit of u)
    # s, rollout duration ~ U[0, t_max]. The approach axis decays at rate w_axial * gain = 0.5 /s, so 12 s
    # spans 25 cm down to < 1 mm: coarse far from the goal, dense near it (paper IV-B). 6 s left the last
    # 1-2 cm (where the closed loop must converge) almost unsampled and the network stalled there.
    t_max: float = 12.0

    def __post_init__(self):
        if not (0 < self.dt <= 0.2):
            raise ValueError(f"dt must be in (0, 0.2] s, got {self.dt}")
        if self.gain <= 0 or self.t_max < 0:
            raise ValueError(f"gain must be > 0 and t_max >= 0, got gain={self.gain}, t_max={self.t_max}")


class ShardedConfig:
    """What ``generate`` and ``build_manifest`` need of a dataset config (a dataclass with ``mugs``,
    ``scenes`` and ``scenes_per_shard``): instance count, shard count, JSON form and its digest."""

    #: fields left out of the digest (where a file lies, how many threads): they do not change the data
    DIGEST_SKIP: tuple = ()
    #: fields that enter the digest only when they differ from their defaults: a config that leaves them
    #: alone has the digest of a config without them
    DIGEST_WHEN_SET: tuple = ()

    @property
    def k_max(self) -> int:
        return self.mugs[1]

    def input_files(self) -> tuple:
        """Files the samplers read (an executor ships them to workers that lack them)."""
        return ()

    @property
    def n_shards(self) -> int:
        return -(-self.scenes // self.scenes_per_shard)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))

    def digest(self) -> str:
        d = {k: v for k, v in self.to_dict().items() if k not in self.DIGEST_SKIP}
        for f in fields(self):
            if f.name in self.DIGEST_WHEN_SET:
                default = f.default if f.default is not MISSING else f.default_factory()
                if json.loads(json.dumps(asdict(default) if is_dataclass(default) else default)) == d[f.name]:
                    del d[f.name]
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class DatagenConfig(ShardedConfig):
    preset: str = "edge"
    scenes: int = 100
    samples_per_scene: int = 5
    seed: int = 0
    mugs: tuple = (1, 3)  # instances per scene, inclusive
    scenes_per_shard: int = 20
    val_every: int = 10  # scene i is validation when i % val_every == val_every - 1 (scene-level 90/10)
    max_sample_tries: int = 10
    start: StartPoseConfig = field(default_factory=StartPoseConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    # share of scenes without a mug (drawn per scene on a stream of its own): every IoC label 0, no V/u
    # target; the arm rolls out towards a mug pose drawn in the workspace that holds no mug
    empty_fraction: float = 0.0
    # share of scenes with look-alikes (objects of mug size and colour that are never targets: IoC 0 on
    # their cells unless a mug covers them), drawn per scene on the scene's own stream
    lookalike_prob: float = 0.0
    lookalikes: LookalikeConfig = field(default_factory=LookalikeConfig)  # their count, kinds, placement
    # the simulator's scene sampler: randomisation ranges, the rendering camera's perturbation
    # (camera_perturb_*: the frames move, the crop, intrinsics and labels stay the calibration's), textures
    scene: SceneConfig = field(default_factory=SceneConfig)
    # the camera the IoC boxes are projected through: "calibration" (the calibration pose, whatever the
    # rendering camera) or "render" (the pose the frame is rendered from: the cells where the mugs are seen).
    # V, u and T_base_goal are base-frame labels and do not depend on it
    ioc_view: str = "calibration"
    # the network image's degradations (lyrn_train.degrade), per sample on its own stream: an occluder,
    # then the camera's blur, noise and JPEG compression; the labels do not change
    occluders: OccluderConfig = field(default_factory=OccluderConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    # a share of the samples rolled out towards a goal beside the followed mug (lyrn_train.near_miss),
    # per sample on its own stream; the labels are the real mugs'
    near_miss: NearMissConfig = field(default_factory=NearMissConfig)
    profile: str = "default"  # the PROFILES entry the options came from (a label: the fields are the data)
    # the pose baseline's labels (lyrn_runtime.pose_points): each instance's T_base_mug and its 9 control
    # points in input pixels through the rendering camera, and that camera (``T_base_mug``, ``keypoints``,
    # ``T_base_cam``)
    pose_labels: bool = False

    DIGEST_WHEN_SET = ("empty_fraction", "lookalike_prob", "lookalikes", "scene", "ioc_view", "occluders",
                       "sensor", "near_miss", "profile", "pose_labels")

    def __post_init__(self):
        get_preset(self.preset)
        for name in ("empty_fraction", "lookalike_prob"):
            if not (0.0 <= getattr(self, name) <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.ioc_view not in IOC_VIEWS:
            raise ValueError(f"ioc_view must be one of {IOC_VIEWS}, got {self.ioc_view!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {self.profile!r}")
        if self.scenes < 1 or self.samples_per_scene < 1 or self.scenes_per_shard < 1:
            raise ValueError(
                f"scenes, samples_per_scene and scenes_per_shard must be >= 1, got "
                f"{self.scenes}, {self.samples_per_scene}, {self.scenes_per_shard}"
            )
        if not (1 <= self.mugs[0] <= self.mugs[1] <= 4):
            raise ValueError(f"mugs must be (lo, hi) with 1 <= lo <= hi <= 4, got {self.mugs}")

    @classmethod
    def from_profile(cls, name: str = "default", **overrides) -> DatagenConfig:
        """The config of profile ``name`` (``PROFILES``) with ``overrides`` on top."""
        if name not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {name!r}")
        return cls(**{**PROFILES[name], **overrides, "profile": name})


#: Named option sets of ``DatagenConfig`` (``lyrn datagen --profile NAME``). ``robust``: data that teaches
#: absence and difference and tolerates calibration error: 10 % of scenes without a mug; look-alikes in
#: half the scenes (1-3, half of them beside a mug, scale 0.8-1.2, sizes on a 2 mm grid); the rendering
#: camera perturbed per scene by up to 2 deg and 2 cm (uniform; the camera-error shift's 1.5 deg / 1 cm lie
#: inside) on top of the default jitter, with the IoC where the mugs are seen; noise textures; mug colours
#: of any saturation and HSV value 0.08-1; light from grazing to steep (direction z 0.15-1.5), tinted
#: (channels 0.55-1), ambient 0.12-0.7, diffuse 0.3-1, specular 0-0.6; an occluder (5-25 % of the image) on
#: 20 % of the samples; blur (0.3-1.2 px) on 30 %, noise (std 1-8) and JPEG (quality 30-90) on 50 % each.
#: The light and mug-colour ranges contain those of the light and colour shifts (lyrn_train.shifts).
PROFILES: dict[str, dict] = {
    "default": {},
    "robust": dict(
        empty_fraction=0.10,
        lookalike_prob=0.5,
        lookalikes=LookalikeConfig(count=(1, 3), beside_prob=0.5, scale=(0.8, 1.2), size_step=0.002),
        ioc_view="render",
        scene=SceneConfig(
            camera_perturb_rot=float(np.radians(2.0)),
            camera_perturb_pos=0.02,
            noise_textures=True,
            mug_saturation=(0.0, 1.0),
            mug_value=(0.08, 1.0),
            light_dir_z=(0.15, 1.5),
            light_color=(0.55, 1.0),
            light_ambient=(0.12, 0.7),
            light_diffuse=(0.3, 1.0),
            light_specular=(0.0, 0.6),
        ),
        occluders=OccluderConfig(prob=0.2),
        sensor=SensorConfig(blur_prob=0.3, noise_prob=0.5, jpeg_prob=0.5),
    ),
}

