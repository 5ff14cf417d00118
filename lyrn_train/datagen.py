"""Data generation (paper IV-B, IV-C): simulated scenes, start poses, cLf rollouts, exact labels,
written as a sharded dataset folder by several processes, resumable and deterministic by seed.

Per scene (seeded by ``scene_seed(seed, index)``): 1-3 identical mugs plus clutter from the simulator's
scene sampler. Per sample: a reachable, collision-free start pose from ``sampling.sample_start_q``; one
instance picked at random; the cLf controller run kinematically (``q += dt * gain * u``, u clamped to
the joint speed limit) for a duration uniform in ``[0, T_max]``; at the end, the image (through the
shared ``preprocess``) and, for every instance, ``V``, ``u`` (``clf_control``, damped and bounded),
``T_base_goal``; ``J^T Q J`` at q; and the grid's ``ioc`` / ``owner`` maps. Format: docs/DESIGN.md.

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

Options enter the config digest only when set (``ShardedConfig.DIGEST_WHEN_SET``), and the manifest's
``config`` records all of them; the per-sample records they add are ``OPTIONAL_KEYS``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
import zipfile
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path

import click
import numpy as np

from lyrn_runtime import kinematics as kin
from lyrn_runtime.atomic import atomic_write_bytes, atomic_write_text
from lyrn_runtime.lyapunov import DEFAULT_CLF, MUG_SYMMETRY, clf_control, jtqj
from lyrn_runtime.objects import mug_goal
from lyrn_runtime.preprocess import CropResize, preprocess
from lyrn_runtime.sim.camera import network_render_scale
from lyrn_runtime.sim.distractors import LookalikeConfig, lookalike_corners, place_lookalikes
from lyrn_runtime.sim.scene_config import SceneConfig
from lyrn_train.degrade import OccluderConfig, SensorConfig, apply_occluder, apply_sensor
from lyrn_train.executor import (
    Executor,
    executor_from_options,
    executor_options,
    make_executor,
    run_unordered,
)
from lyrn_train.labels import ioc_and_owner, mug_box_input, points_box_input
from lyrn_train.presets import get_preset
from lyrn_train.sampling import PURPOSE_TRAIN, StartPoseConfig, sample_start_q, scene_seed

DATASET_VERSION = 1
_OPTIONS_TAG = 61  # a scene's options (empty or not, look-alikes or not): default_rng([scene seed, tag])
_LOOKALIKE_TAG = 62  # a training scene's look-alikes (the lookalikes shift draws from its own tag)
_IMAGE_TAG = 63  # a sample's image degradations: default_rng([scene seed, tag, sample index in the scene])
MAX_LOOKALIKES = 6  # rows of the lookalike_box record (LookalikeConfig.count's bound)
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
    profile: str = "default"  # the PROFILES entry the options came from (a label: the fields are the data)

    DIGEST_WHEN_SET = ("empty_fraction", "lookalike_prob", "lookalikes", "scene", "ioc_view", "occluders",
                       "sensor", "profile")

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


def rollout(q0: np.ndarray, T_base_goal: np.ndarray, duration: float, cfg: RolloutConfig) -> np.ndarray:
    """Joint angles after running the cLf controller kinematically for ``duration`` seconds."""
    q = np.array(q0, float)
    for _ in range(int(round(duration / cfg.dt))):
        _, u = clf_control(q, T_base_goal)
        qd = np.clip(cfg.gain * u, -kin.QD_MAX, kin.QD_MAX)
        q = q + cfg.dt * qd
    return q


def instance_labels(q: np.ndarray, goals: list[np.ndarray], k_max: int) -> dict:
    """V (K,), u (K, 6), T_base_goal (K, 4, 4) for every instance at q, NaN-padded to ``k_max``."""
    V = np.full(k_max, np.nan, np.float32)
    u = np.full((k_max, 6), np.nan, np.float32)
    G = np.full((k_max, 4, 4), np.nan, np.float32)
    for k, T_goal in enumerate(goals):
        V[k], u[k] = clf_control(q, T_goal)
        G[k] = T_goal
    return {"V": V, "u": u, "T_base_goal": G}


class SceneSampler:
    """Generates the samples of one scene with a simulator instance (one per worker process)."""

    def __init__(self, cfg: DatagenConfig, scene=None):
        from lyrn_runtime.sim.scene import SimScene  # pybullet only where the simulator is used

        self.cfg = cfg
        self.preset = get_preset(cfg.preset)
        self.scene = scene if scene is not None else SimScene(config=cfg.scene)
        calib = self.scene.camera.calib
        self.cr = CropResize(calib.crop, calib.image_size, self.preset.input_size)
        # crop-only frames (lyrn_runtime/sim/camera.py): the same labels, the network image within
        # resampling of the full frame's, in about half the render time; False renders full frames
        self.crop_only = True
        self.render_scale = network_render_scale(self.preset.input_size, calib.crop[2])  # full frames

    def _collides(self, q) -> bool:
        self.scene.set_q(q)
        return bool(self.scene.in_collision())

    def scene_samples(self, index: int) -> list[dict]:
        cfg = self.cfg
        seed = scene_seed(cfg.seed, index, PURPOSE_TRAIN)
        rng = np.random.default_rng(seed)
        sc = self._setup_scene(seed, int(rng.integers(cfg.mugs[0], cfg.mugs[1] + 1)))
        n_mugs, goals = sc["n_mugs"], sc["goals"]
        out = []
        for _ in range(cfg.samples_per_scene):
            for _try in range(cfg.max_sample_tries):
                q0 = sample_start_q(rng, cfg.start, self._collides, self.scene.calib.table_height)
                if q0 is None:
                    continue
                k = int(rng.integers(n_mugs)) if n_mugs else -1
                q = rollout(q0, goals[max(k, 0)], rng.uniform(0.0, cfg.rollout.t_max), cfg.rollout)
                if self._collides(q):
                    continue
                image = preprocess(self.scene.camera.network_frame(self.cr, self.crop_only), self.cr)
                image_rng = np.random.default_rng([seed, _IMAGE_TAG, len(out)])
                image, degraded = self._degrade(image, sc["boxes"], image_rng)
                s = instance_labels(q, goals[:n_mugs], cfg.k_max)
                s.update(
                    image=image,
                    q=q.astype(np.float32),
                    n_instances=np.int8(n_mugs),
                    ioc=sc["ioc"],
                    owner=sc["owner"],
                    JtQJ=jtqj(q).astype(np.float32),
                    followed=np.int8(k),
                    scene_id=np.int64(index),
                    split=np.uint8(index % cfg.val_every == cfg.val_every - 1),
                    **sc["record"],
                    **degraded,
                )
                out.append(s)
                break
        return out

    def _setup_scene(self, seed: int, n_mugs: int) -> dict:
        """Reset the simulator to scene ``seed`` with ``n_mugs`` mugs (or none: ``empty_fraction``) and the
        scene's look-alikes; returns ``n_mugs``, ``goals`` (the mugs', or one phantom goal for a scene
        without a mug), the ``ioc`` / ``owner`` maps and ``record``, the optional per-sample keys. The
        options draw from the scene's own stream, so the main stream (mugs, clutter, colours, start poses,
        rollouts) is the same as without them."""
        cfg, p, scene = self.cfg, self.preset, self.scene
        options = np.random.default_rng([seed, _OPTIONS_TAG])
        empty = bool(options.random() < cfg.empty_fraction) if cfg.empty_fraction > 0 else False
        lookalikes = bool(options.random() < cfg.lookalike_prob) if cfg.lookalike_prob > 0 else False
        scene.reset(seed, n_mugs=0 if empty else n_mugs)
        handles = []
        if lookalikes:
            handles = place_lookalikes(scene, cfg.lookalikes, np.random.default_rng([seed, _LOOKALIKE_TAG]))
        calib = scene.camera.calib  # the calibration: the crop and the intrinsics
        T_render = calib.T_base_cam if scene.camera.T_base_cam is None else scene.camera.T_base_cam
        T_view = T_render if cfg.ioc_view == "render" else calib.T_base_cam
        poses = scene.mug_poses()
        boxes = np.array([mug_box_input(calib.K, T_view, T, self.cr) for T in poses])
        ioc, owner = ioc_and_owner(boxes, p.input_size, p.grid)
        record = {}
        if cfg.lookalike_prob > 0:
            la = np.full((MAX_LOOKALIKES, 4), np.nan, np.float32)
            for i, h in enumerate(handles):
                la[i] = points_box_input(calib.K, T_view, lookalike_corners(scene, h), self.cr)
            record["lookalike_box"] = la
        if _moves_camera(cfg.scene):
            record["camera_error"] = np.array(pose_error(calib.T_base_cam, T_render), np.float32)
        goals = scene.mug_goals() if poses else [self._phantom_goal(options)]
        return {"n_mugs": len(poses), "goals": goals, "ioc": ioc, "owner": owner, "record": record,
                "boxes": [b / p.input_size for b in boxes]}

    def _degrade(self, image: np.ndarray, mug_boxes: list, rng: np.random.Generator) -> tuple:
        """(image, record): the sample's occluder and sensor effects (``DatagenConfig.occluders`` /
        ``sensor``) and their records (``OPTIONAL_KEYS``); the image unchanged and no record when both are
        off."""
        cfg, record = self.cfg, {}
        if cfg.occluders.prob > 0:
            image, box = apply_occluder(image, cfg.occluders, mug_boxes, rng)
            record["occluder"] = np.array(box if box is not None else [np.nan] * 4, np.float32)
        if cfg.sensor.on:
            image, applied = apply_sensor(image, cfg.sensor, rng)
            record["sensor"] = np.array(applied, np.float32)
        return image, record

    def _phantom_goal(self, rng: np.random.Generator) -> np.ndarray:
        """``T_base_goal`` of a mug pose drawn uniformly in the workspace (yaw included): where the rollouts
        of a scene without a mug head, so that its arm poses are those of a reach."""
        sc = self.scene.config
        xy, yaw = (rng.uniform(*sc.workspace_x), rng.uniform(*sc.workspace_y)), rng.uniform(-np.pi, np.pi)
        T = np.eye(4)
        T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[:3, 3] = [xy[0], xy[1], self.scene.calib.table_height]
        return mug_goal(T)


def _moves_camera(sc: SceneConfig) -> bool:
    """Whether the scene config moves the rendering camera by more than the default jitter."""
    return any((sc.camera_perturb_pos, sc.camera_perturb_rot, sc.camera_offset_pos, sc.camera_offset_rot))


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation m) between two poses."""
    Ta, Tb = np.asarray(T_a, float), np.asarray(T_b, float)
    c = np.clip((np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c))), float(np.linalg.norm(Tb[:3, 3] - Ta[:3, 3]))


SHARD_KEYS = (
    "image",
    "q",
    "V",
    "u",
    "T_base_goal",
    "n_instances",
    "ioc",
    "owner",
    "JtQJ",
    "followed",
    "scene_id",
    "split",
)


def shard_name(i: int) -> str:
    return f"shard-{i:05d}.npz"


def shard_scenes(cfg: DatagenConfig, i: int) -> range:
    return range(i * cfg.scenes_per_shard, min((i + 1) * cfg.scenes_per_shard, cfg.scenes))


def npz_bytes(arrays: dict) -> bytes:
    """``np.savez_compressed`` of ``arrays`` with fixed member timestamps: the same arrays give the same
    bytes, whenever and wherever they are written (``np.load`` reads it)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in arrays.items():
            info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(v), allow_pickle=False)
    return buf.getvalue()


#: per-sample keys written only by the options that fill them (a default dataset has none of them):
#: ``lookalike_box`` (N, 6, 4) float32, the look-alikes' projected boxes (input px, NaN rows: none; through
#: the IoC's camera); ``camera_error`` (N, 2) float32, the rendering camera against the calibration (deg, m);
#: ``occluder`` (N, 4) float32, its box in fractions of the image (NaN: none); ``sensor`` (N, 3) float32, the
#: blur sigma (px), noise std (grey levels) and JPEG quality applied (0: not applied)
OPTIONAL_KEYS = ("lookalike_box", "camera_error", "occluder", "sensor")


def stack_samples(samples: list[dict]) -> dict:
    keys = SHARD_KEYS + tuple(k for k in OPTIONAL_KEYS if k in samples[0])
    return {k: np.stack([s[k] for s in samples]) for k in keys}


def shard_is_complete(path: Path) -> int | None:
    """Sample count of a readable shard with every key, else None."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if not all(k in z.files for k in SHARD_KEYS):
                return None
            return int(z["q"].shape[0])
    except Exception:
        return None


_WORKER: dict = {}


def _worker_init(sampler_cls, cfg):
    _WORKER["sampler"] = sampler_cls(cfg)


def _worker_shard(i: int) -> tuple[int, int, bytes]:
    """(shard index, sample count, the shard file's bytes); the caller writes the file."""
    sampler = _WORKER["sampler"]
    samples = [s for idx in shard_scenes(sampler.cfg, i) for s in sampler.scene_samples(idx)]
    if not samples:
        raise RuntimeError(f"shard {i} produced no sample (scenes {list(shard_scenes(sampler.cfg, i))})")
    return i, len(samples), npz_bytes(stack_samples(samples))


def build_manifest(cfg: ShardedConfig, calib, shards: list[dict], complete: bool) -> dict:
    """The dataset's manifest.json (format in docs/DESIGN.md); ``cfg`` also has ``preset``, ``seed`` and
    ``val_every`` (``DatagenConfig``, ``dagger.DaggerConfig``)."""
    p = get_preset(cfg.preset)
    n_val_scenes = sum(1 for i in range(cfg.scenes) if i % cfg.val_every == cfg.val_every - 1)
    return {
        "version": DATASET_VERSION,
        "preset": p.to_dict(),
        "input_size": p.input_size,
        "grid": p.grid,
        "K_max": cfg.k_max,
        "crop": list(calib.crop),
        "full_size": list(calib.image_size),
        "calibration": calib.to_dict(),
        "T_flange_tcp": kin.T_FLANGE_TCP.tolist(),
        "symmetry": {
            "continuous_z": MUG_SYMMETRY.continuous_z,
            "discrete": [list(map(list, R)) for R in MUG_SYMMETRY.discrete],
        },
        "channel_order": "RGB",
        "clf": DEFAULT_CLF.to_dict(),
        "u_bound_rad_s": DEFAULT_CLF.u_max,
        "config": cfg.to_dict(),
        "config_digest": cfg.digest(),
        "seed": cfg.seed,
        "n_scenes": cfg.scenes,
        "samples_per_scene": getattr(cfg, "samples_per_scene", None),
        "split": {
            "rule": f"scene_index % {cfg.val_every} == {cfg.val_every - 1} -> val",
            "val_scenes": n_val_scenes,
            "train_scenes": cfg.scenes - n_val_scenes,
        },
        "shards": shards,
        "counts": {"samples": sum(s["n"] for s in shards)},
        "versions": {"lyrn_dataset": DATASET_VERSION, "numpy": np.__version__},
        "complete": complete,
    }


def generate(
    cfg: DatagenConfig,
    out: str | os.PathLike,
    workers: int = 1,
    progress: bool = True,
    sampler_cls=None,
    label: str = "datagen",
    executor: Executor | None = None,
) -> dict:
    """Generate (or resume) the dataset ``out``; returns the manifest. ``sampler_cls(cfg)`` builds one
    worker's sampler, whose ``scene_samples(index)`` lists the samples of scene ``index`` (default
    ``SceneSampler``; ``lyrn_train.dagger`` passes its closed-loop collector). Shards are made on
    ``executor`` (default: a local pool of ``workers`` processes) and written here. The progress bar
    counts scenes."""
    sampler_cls = SceneSampler if sampler_cls is None else sampler_cls
    executor = make_executor(workers=workers) if executor is None else executor
    from calibration.io import load as load_calibration

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mpath = out / "manifest.json"
    if mpath.exists():
        old = json.loads(mpath.read_text())
        if old.get("config_digest") != cfg.digest():
            raise click.ClickException(f"{out} holds a dataset with another config; use a new --out folder")
    for tmp in out.glob(".shard-*.tmp*"):
        tmp.unlink()
    calib = load_calibration(None)
    done = {}
    for i in range(cfg.n_shards):
        n = shard_is_complete(out / shard_name(i))
        if n is not None:
            done[i] = n
    todo = [i for i in range(cfg.n_shards) if i not in done]

    def shards_list():
        return [
            {
                "name": shard_name(i),
                "n": done[i],
                "scene_range": [shard_scenes(cfg, i)[0], shard_scenes(cfg, i)[-1] + 1],
            }
            for i in sorted(done)
        ]

    atomic_write_text(mpath, json.dumps(build_manifest(cfg, calib, shards_list(), False), indent=1))
    t0 = time.monotonic()
    produced = 0
    with click.progressbar(
        length=cfg.scenes,
        label=label,
        show_pos=True,
        file=None if progress else open(os.devnull, "w"),
        item_show_func=lambda r: r,
    ) as bar:
        bar.update(sum(len(shard_scenes(cfg, i)) for i in done))
        init, files = (sampler_cls, cfg), cfg.input_files()
        with run_unordered(executor, _worker_init, init, _worker_shard, todo, files) as results:
            for i, n, data in results:
                atomic_write_bytes(out / shard_name(i), data)
                done[i] = n
                produced += n
                bar.current_item = f"{produced / max(time.monotonic() - t0, 1e-9):.1f} samples/s"
                bar.update(len(shard_scenes(cfg, i)))
                atomic_write_text(
                    mpath, json.dumps(build_manifest(cfg, calib, shards_list(), False), indent=1)
                )
    manifest = build_manifest(cfg, calib, shards_list(), True)
    manifest["generation"] = {
        "seconds": time.monotonic() - t0,
        "samples_generated": produced,
        **executor.cfg.record(),
    }
    atomic_write_text(mpath, json.dumps(manifest, indent=1))
    return manifest


@click.group("datagen", invoke_without_command=True)
@click.option("--scenes", type=int, default=DatagenConfig.scenes, show_default=True, help="Number of scenes.")
@click.option(
    "--samples-per-scene",
    type=int,
    default=DatagenConfig.samples_per_scene,
    show_default=True,
    help="Samples (start pose + rollout) per scene.",
)
@click.option(
    "--preset",
    type=click.Choice(["tiny", "edge", "paper"]),
    default=DatagenConfig.preset,
    show_default=True,
    help="Input size and grid of the network the data is for.",
)
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes.")
@click.option(
    "--seed", type=int, default=DatagenConfig.seed, show_default=True, help="Base seed of the scenes."
)
@click.option(
    "--scenes-per-shard",
    type=int,
    default=DatagenConfig.scenes_per_shard,
    show_default=True,
    help="Scenes per shard file (the unit of resume).",
)
@click.option(
    "--out", type=click.Path(file_okay=False), help="Dataset folder (created; resumed if it exists)."
)
@click.option(
    "--profile",
    type=click.Choice(sorted(PROFILES)),
    default=DatagenConfig.profile,
    show_default=True,
    help="Scene and image options (lyrn_train.datagen.PROFILES): 'robust' adds empty scenes, look-alikes, "
    "camera pose perturbation, wider light and colours, noise textures, occluders, blur, noise and JPEG.",
)
@click.option(
    "--empty-fraction",
    type=click.FloatRange(0.0, 1.0),
    default=None,
    help="Share of scenes without a mug (default: the profile's).",
)
@click.option(
    "--lookalike-prob",
    type=click.FloatRange(0.0, 1.0),
    default=None,
    help="Share of scenes with 1-3 look-alikes, never targets (default: the profile's).",
)
@click.option(
    "--camera-perturb-deg",
    type=click.FloatRange(0.0, 5.7),
    default=None,
    help="Rendering camera turned per scene by up to this, deg (default: the profile's).",
)
@click.option(
    "--camera-perturb-cm",
    type=click.FloatRange(0.0, 10.0),
    default=None,
    help="Rendering camera moved per scene by up to this, cm (default: the profile's).",
)
@executor_options
@click.pass_context
def datagen_cmd(
    ctx, scenes, samples_per_scene, preset, workers, seed, scenes_per_shard, out, profile, empty_fraction,
    lookalike_prob, camera_perturb_deg, camera_perturb_cm, executor, address
):
    """Generate a labelled dataset in the simulator (resumes an interrupted run in the same --out)."""
    if ctx.invoked_subcommand is not None:
        return
    if not out:
        raise click.UsageError("--out DIR is required")
    n_val = DatagenConfig.val_every
    if scenes < n_val:
        raise click.UsageError(
            f"--scenes {scenes} gives no validation scene (scene i is validation when i % {n_val} == "
            f"{n_val - 1}; 'lyrn train' needs one): give --scenes >= {n_val}"
        )
    options = {"empty_fraction": empty_fraction, "lookalike_prob": lookalike_prob}
    cfg = DatagenConfig.from_profile(
        profile,
        preset=preset,
        scenes=scenes,
        samples_per_scene=samples_per_scene,
        seed=seed,
        scenes_per_shard=scenes_per_shard,
        **{k: v for k, v in options.items() if v is not None},
    )
    camera = {}
    if camera_perturb_deg is not None:
        camera["camera_perturb_rot"] = float(np.radians(camera_perturb_deg))
    if camera_perturb_cm is not None:
        camera["camera_perturb_pos"] = camera_perturb_cm / 100.0
    if camera:
        cfg = replace(cfg, scene=replace(cfg.scene, **camera))
    m = generate(cfg, out, executor=executor_from_options(executor, workers, address))
    g = m["generation"]
    size = sum(f.stat().st_size for f in Path(out).glob("shard-*.npz"))
    click.echo(
        f"{m['counts']['samples']} samples in {len(m['shards'])} shards, {g['seconds']:.1f} s "
        f"({g['samples_generated'] / max(g['seconds'], 1e-9):.1f} samples/s with {workers} workers), "
        f"{size / 1e6:.1f} MB ({size / 1e6 / max(m['counts']['samples'], 1) * 1000:.1f} MB per 1000 samples)"
    )


@datagen_cmd.command("inspect")
@click.argument("data", type=click.Path(exists=True, file_okay=False))
@click.option("--index", type=int, default=0, show_default=True, help="Sample index over all shards.")
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True, help="PNG to write.")
@click.option("--scale", type=int, default=4, show_default=True, help="Upscaling of the network image.")
def inspect_cmd(data, index, output, scale):
    """Draw one sample: the image with the grid, IoC shading, cell owners and each instance's V and |u|."""
    from lyrn_train.inspect import load_sample, render_sample

    try:
        sample = load_sample(data, index)
    except (IndexError, FileNotFoundError, KeyError, ValueError) as e:
        raise click.ClickException(f"cannot read sample {index} of {data}: {e}") from e
    img = render_sample(sample, scale)
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise click.ClickException("PNG encoding failed")
    atomic_write_bytes(output, buf.tobytes())
    click.echo(f"wrote {output}")
