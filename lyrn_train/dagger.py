"""Closed-loop data aggregation (DAgger; Ross, Gordon and Bagnell, AISTATS 2011) for the reaching policy.

Why: ``lyrn datagen`` places every sample on a rollout of the *ground-truth* cLf controller. In closed
loop the network's own errors take the arm off those rollouts, into states the data never showed: a
network trained on the offline data alone reads V at 0.36-0.47 of the true value on the states it drives
into, so the arm stops or crawls short of the goal (edge-r0 in docs/experiments.md). DAgger closes that
gap: run the trained policy, record the states *it* visits, label them with the exact cLf (the expert),
add them to the data and train again.

What one scene does (seeded by ``scene_seed(seed, index, PURPOSE_DAGGER)``, a stream disjoint from the
offline data and from every evaluation protocol): ``mugs`` (1-3 by default) and clutter from the
simulator's scene sampler; ``starts_per_scene`` start poses from the data generator's sampler; from each,
the ONNX ``Policy`` is run closed loop at ``1 / dt`` Hz on the rendered camera frames (the frame through
the runtime's own preprocessing is what is stored) by the evaluation's ``LoopRunner``, on a
``lyrn_runtime.sim.kinematic_arm.KinematicArm`` that integrates the command exactly, ``q += dt * qd`` (the
data generator's rollout model; a command into collision is refused and ends the trajectory). Every
``record_every`` frames the state is recorded, unless
the arm has moved less than ``min_dq`` rad (any joint) since the last record; the last state of a
trajectory (converged, stopped, in collision next, or the time limit) is always recorded, because a false
convergence is the state that most needs a label. Labels are ``datagen.instance_labels`` for every
instance, the same IoC/owner maps and ``J^T Q J`` as the offline data: the output folder is a regular
dataset (``lyrn train --data OFFLINE --data THIS --init CKPT`` fine-tunes on the union).

The scene options of the data generator (``datagen_config``: ``empty_fraction``, ``lookalike_prob`` /
``lookalikes``, ``scene`` with its randomisation and the rendering camera's perturbation, ``ioc_view``;
``--profile robust`` sets the robust profile's) shape the scenes the same way (``scene_sampler.setup_scene``):
the policy then drives on mug-less scenes, beside look-alikes and through a moved camera, and the states it
visits there are labelled (IoC 0 everywhere on a scene without a mug, ``followed`` -1). The image
degradations (occluders, blur, noise, JPEG) are not applied: the policy sees the rendered frame.

``move_prob > 0`` adds the dynamic protocol's perturbation: in that fraction of the trajectories the
followed mug is moved 10-20 cm to a free place (``closed_loop.free_spot``) at 0.4-1.6 s; the goals and
IoC/owner maps are recomputed there, and the mugs go back before the scene's next start.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.lyapunov import jtqj
from lyrn_runtime.model_meta import file_sha256  # noqa: F401  (re-exported: DaggerConfig.model_sha256)
from lyrn_runtime.preprocess import CropResize, preprocess
from lyrn_runtime.sim.distractors import LookalikeConfig
from lyrn_runtime.sim.scene_config import SceneConfig
from lyrn_train.datagen import ShardedConfig, generate, instance_labels
from lyrn_train.datagen_config import IOC_VIEWS, PROFILES, DatagenConfig
from lyrn_train.evaluator import majority_owner
from lyrn_train.executor import Executor, executor_from_options, executor_options
from lyrn_train.labels import ioc_and_owner, mug_box_input
from lyrn_train.presets import get_preset
from lyrn_train.protocols import free_spot
from lyrn_train.sampling import PURPOSE_DAGGER, StartPoseConfig, sample_start_q, scene_seed
from lyrn_train.scene_sampler import setup_scene


@dataclass(frozen=True)
class DaggerConfig(ShardedConfig):
    """Closed-loop collection with a trained ONNX policy (units: s, rad). The digest skips the model's
    path and the thread count: the model's content (``model_sha256``) counts."""

    DIGEST_SKIP = ("model", "threads")
    DIGEST_WHEN_SET = ("empty_fraction", "lookalike_prob", "lookalikes", "scene", "ioc_view", "profile")
    #: the ``DatagenConfig`` scene options a DAgger run takes (``from_profile`` keeps these of a profile)
    SCENE_OPTIONS = ("empty_fraction", "lookalike_prob", "lookalikes", "scene", "ioc_view")

    model: str  # ONNX file from ``lyrn export``
    preset: str  # the model's preset (its metadata's lyrn.preset): the dataset's input size and grid
    model_sha256: str = ""  # provenance; part of the digest, so a resume with another model is refused
    scenes: int = 200
    starts_per_scene: int = 2
    seed: int = 0
    mugs: tuple = (1, 3)  # instances per scene, inclusive (the offline data's range)
    max_time: float = 10.0  # s of closed loop per trajectory
    dt: float = 0.02  # s, frame period (the evaluation's 50 Hz)
    record_every: int = 10  # frames between records (5 Hz at 50 Hz)
    min_dq: float = 0.005  # rad: a record needs the arm to have moved this much (max over joints)
    scenes_per_shard: int = 10
    val_every: int = 10  # scene i is validation when i % val_every == val_every - 1
    threads: int = 1  # onnxruntime threads per worker
    start: StartPoseConfig = field(default_factory=StartPoseConfig)
    # The dynamic protocol's perturbation: with probability move_prob a trajectory has its followed mug
    # moved move_distance m to a free place at move_time s. The states after a move (the arm low and
    # committed, the mug suddenly elsewhere) are the ones a reach from a start pose never visits.
    move_prob: float = 0.0
    move_distance: tuple = (0.10, 0.20)  # m
    move_time: tuple = (0.4, 1.6)  # s after the start
    # the data generator's scene options (datagen_config.DatagenConfig, same meaning and defaults)
    empty_fraction: float = DatagenConfig.empty_fraction
    lookalike_prob: float = DatagenConfig.lookalike_prob
    lookalikes: LookalikeConfig = field(default_factory=LookalikeConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    ioc_view: str = DatagenConfig.ioc_view
    profile: str = DatagenConfig.profile  # the datagen PROFILES entry the scene options came from (a label)

    @classmethod
    def from_profile(cls, name: str = "default", **fields_) -> DaggerConfig:
        """The config with the scene options (``SCENE_OPTIONS``) of datagen profile ``name``; ``fields_``
        on top (an unknown ``name`` is refused by the validation)."""
        scene_options = {k: v for k, v in PROFILES.get(name, {}).items() if k in cls.SCENE_OPTIONS}
        return cls(**{**scene_options, **fields_, "profile": name})

    def input_files(self) -> tuple:
        return (self.model,)

    def to_dict(self) -> dict:
        d = super().to_dict()
        if self.move_prob == 0.0:  # without moves the move fields stay out of the digest (stable digests)
            for k in ("move_prob", "move_distance", "move_time"):
                d.pop(k)
        return d

    def __post_init__(self):
        get_preset(self.preset)
        if self.scenes < 1 or self.starts_per_scene < 1 or self.scenes_per_shard < 1:
            raise ValueError(
                f"scenes, starts_per_scene and scenes_per_shard must be >= 1, got "
                f"{self.scenes}, {self.starts_per_scene}, {self.scenes_per_shard}"
            )
        if not (1 <= self.mugs[0] <= self.mugs[1] <= 4):
            raise ValueError(f"mugs must be (lo, hi) with 1 <= lo <= hi <= 4, got {self.mugs}")
        if not (1e-3 <= self.dt <= 0.1) or not (self.dt <= self.max_time <= 3600.0):
            raise ValueError(  # the closed loop's period and time limit (lyrn_runtime.loop.LoopConfig)
                f"need 1e-3 <= dt <= 0.1 s and dt <= max_time <= 3600 s, got dt={self.dt}, "
                f"max_time={self.max_time}"
            )
        for name in ("move_prob", "empty_fraction", "lookalike_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.ioc_view not in IOC_VIEWS:
            raise ValueError(f"ioc_view must be one of {IOC_VIEWS}, got {self.ioc_view!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {self.profile!r}")
        (d0, d1), (t0, t1) = self.move_distance, self.move_time
        if not (0 < d0 <= d1 and 0 <= t0 <= t1):
            raise ValueError(
                f"need 0 < move_distance lo <= hi (m) and 0 <= move_time lo <= hi (s), got "
                f"{self.move_distance}, {self.move_time}"
            )
        if self.record_every < 1 or self.min_dq < 0 or self.threads < 1:
            raise ValueError(
                f"need record_every >= 1, min_dq >= 0, threads >= 1; got "
                f"{self.record_every}, {self.min_dq}, {self.threads}"
            )


def followed_instance(k: int | None, V_true: np.ndarray) -> int:
    """``k`` (the majority owner of the chosen cluster's cells), else the instance with least V."""
    return int(np.nanargmin(V_true)) if k is None else k


class DaggerSampler:
    """One worker's simulator and policy; ``scene_samples(index)`` runs that scene's trajectories."""

    def __init__(self, cfg: DaggerConfig, scene=None, policy=None):
        from lyrn_runtime.control import ControlConfig
        from lyrn_runtime.policy import Policy
        from lyrn_runtime.sim.scene import SimScene

        self.cfg = cfg
        self.preset = get_preset(cfg.preset)
        self.scene = scene if scene is not None else SimScene(config=cfg.scene)
        self.policy = policy if policy is not None else Policy.load(
            cfg.model, threads=cfg.threads, control=ControlConfig(dt=cfg.dt))  # the clamps' first period
        if (self.policy.meta.input_size, self.policy.meta.grid) != (self.preset.input_size, self.preset.grid):
            raise ValueError(
                f"model {cfg.model} has input {self.policy.meta.input_size}, grid {self.policy.meta.grid}; "
                f"preset {cfg.preset!r} needs {self.preset.input_size}, {self.preset.grid}"
            )
        # the closed-loop evaluation's frames (closed_loop.Evaluator): crop-only (lyrn_runtime/sim/camera.py),
        # or with crop_only False the full frame at network_render_scale
        self.crop_only = True
        self.stats = {"trajectories": 0, "frames": 0, "records": 0, "ends": {}}

    def _collides(self, q) -> bool:
        self.scene.set_q(q)
        return bool(self.scene.in_collision())

    def scene_samples(self, index: int) -> list[dict]:
        cfg, p = self.cfg, self.preset
        seed = scene_seed(cfg.seed, index, PURPOSE_DAGGER)
        rng = np.random.default_rng(seed)
        n_mugs = int(rng.integers(cfg.mugs[0], cfg.mugs[1] + 1))
        calib = self.scene.camera.calib
        cr = CropResize(calib.crop, calib.image_size, p.input_size)
        sc = setup_scene(self.scene, cfg, seed, n_mugs, cr, p)  # n_mugs 0 on an empty scene
        self._T_view, n_mugs = sc["T_view"], sc["n_mugs"]
        ctx = dict(index=index, n_mugs=n_mugs, cr=cr, record=sc["record"])
        out = []
        home = self.scene.mug_poses()
        for _ in range(cfg.starts_per_scene):
            q0 = sample_start_q(rng, cfg.start, self._collides, calib.table_height)
            if q0 is None:
                continue
            move = None
            if cfg.move_prob > 0.0 and rng.uniform() < cfg.move_prob:
                t_move = float(rng.uniform(*cfg.move_time))
                move = {"t": t_move, "rng": np.random.default_rng(rng.integers(2**63))}
            out.extend(self.trajectory(q0, move=move, **ctx))  # labels from the mugs' places
            if move is not None and move.get("done"):  # put the scene back for the next start
                for i, T in enumerate(home):
                    self.scene.move_mug(i, T)
        return out

    def _labels(self, cr: CropResize) -> tuple[list, np.ndarray, np.ndarray]:
        """``(goals, ioc, owner)`` at the mugs' current places: every instance's T_base_goal and the
        IoC/owner maps of their boxes projected through the scene's IoC camera (``ioc_view``)."""
        calib, p = self.scene.camera.calib, self.preset
        boxes = np.array([mug_box_input(calib.K, self._T_view, T, cr) for T in self.scene.mug_poses()])
        return (self.scene.mug_goals(), *ioc_and_owner(boxes, p.input_size, p.grid))

    def trajectory(self, q0, index, n_mugs, cr, move: dict | None = None, record: dict | None = None) -> list:
        """Run the policy from ``q0`` through ``LoopRunner`` on a ``KinematicArm``; the recorded samples
        (see the module doc for the rule). ``move``: ``{"t": s, "rng": Generator}`` moves the followed mug
        at time t (``done`` is set once moved); ``record``: the scene's optional per-sample keys
        (``setup_scene``), added to every sample."""
        from lyrn_runtime.loop import LoopConfig, LoopRunner
        from lyrn_runtime.sim.kinematic_arm import KinematicArm

        cfg, scene = self.cfg, self.scene
        n_frames = int(round(cfg.max_time / cfg.dt))
        lab = dict(zip(("goals", "ioc", "owner"), self._labels(cr), strict=True))
        st = {"f": 0, "k": None, "q_last": None, "pending": None, "cmd": None, "error": None}
        out: list = []

        def sample(q, frame, k, labels):
            s = instance_labels(q, labels["goals"], cfg.k_max)
            s.update(
                image=preprocess(frame, cr), q=q.astype(np.float32), n_instances=np.int8(n_mugs),
                ioc=labels["ioc"], owner=labels["owner"], JtQJ=jtqj(q).astype(np.float32),
                followed=np.int8(followed_instance(k, s["V"]) if n_mugs else -1),
                scene_id=np.int64(index), split=np.uint8(index % cfg.val_every == cfg.val_every - 1),
                **(record or {}),
            )
            out.append(s)
            st["q_last"] = q.copy()

        def before_frame():
            """The move, at the start of the first frame at or after its time on which the previous frame
            followed a mug (the arm already at this frame's q; the frame then renders the new place)."""
            if (move is None or move.get("done") or st["k"] is None or st["f"] * cfg.dt < move["t"]
                    or free_spot(scene, st["k"], move["rng"], cfg.move_distance) is None):
                return
            move["done"] = True
            lab.update(zip(("goals", "ioc", "owner"), self._labels(cr), strict=True))
            self.stats["moves"] = self.stats.get("moves", 0) + 1

        def on_frame(frame, cmd, q, t):
            try:
                f, st["f"], st["cmd"] = st["f"], st["f"] + 1, cmd
                k = st["k"] = majority_owner(cmd, lab["owner"])
                moved = st["q_last"] is None or float(np.max(np.abs(q - st["q_last"]))) >= cfg.min_dq
                st["pending"] = None
                if f % cfg.record_every == 0 and moved:
                    sample(q, frame, k, lab)
                else:  # recorded only if it is the trajectory's last state
                    st["pending"] = (q.copy(), frame.copy(), k, dict(lab))
            except Exception as e:  # LoopRunner stops the arm on it; re-raised below with its traceback
                st["error"] = e
                raise

        loop = LoopConfig(period=cfg.dt, max_time=(n_frames - 0.5) * cfg.dt, grasp=False)
        scene.set_q(q0)
        arm = KinematicArm(scene, cfg.dt)
        fps = scene.camera.fps
        try:
            scene.camera.fps = 1.0 / cfg.dt  # a frame every period
            scene.camera.set_network_view(cr, self.crop_only)
            camera = _BeforeRead(scene.camera, before_frame)
            with LoopRunner(arm, arm, camera, self.policy, config=loop, clock=lambda: scene.time,
                            on_frame=on_frame) as runner:
                res = runner.run()
        finally:
            scene.camera.fps = fps
        if st["error"] is not None:
            raise RuntimeError(f"closed-loop collection failed: {res.reason}") from st["error"]
        if res.status == "error":
            raise RuntimeError(f"closed-loop collection failed: {res.reason}")
        if st["pending"] is not None:
            sample(*st["pending"])
        self.stats["trajectories"] += 1
        self.stats["frames"] += st["f"]
        self.stats["records"] += len(out)
        end = _end_label(res, arm.collided and st["f"] < n_frames, st["cmd"])
        self.stats["ends"][end] = self.stats["ends"].get(end, 0) + 1
        return out


class _BeforeRead:
    """A camera whose ``read()`` first calls ``before()`` (the scene's change before the next frame)."""

    def __init__(self, inner, before):
        self.inner, self.before = inner, before

    def read(self):
        self.before()
        return self.inner.read()


def _end_label(res, collided: bool, cmd) -> str:
    """How a trajectory ended, for the collection's stats: ``collision`` (a command into collision before
    the last frame), the last command's status when it is not ``tracking`` (``converged``, ``stopped``,
    ``no_target``), the loop's own stop (``stopped``), else ``timeout``."""
    if collided:
        return "collision"
    status = "" if cmd is None else str(cmd.status)
    if status not in ("tracking", ""):
        return status
    return "stopped" if res.status == "stopped" else "timeout"


def collect(
    cfg: DaggerConfig, out: str | Path, workers: int = 1, progress: bool = True,
    executor: Executor | None = None,
) -> dict:
    """Collect (or resume) the closed-loop dataset ``out`` on ``executor`` (default: a local pool of
    ``workers`` processes); returns its manifest."""
    m = generate(cfg, out, workers=workers, progress=progress, sampler_cls=DaggerSampler, label="dagger",
                 executor=executor)
    m["dagger"] = {"model": cfg.model, "model_sha256": cfg.model_sha256, "purpose": PURPOSE_DAGGER}
    from lyrn_runtime.atomic import atomic_write_text

    atomic_write_text(Path(out) / "manifest.json", json.dumps(m, indent=1))
    return m


@click.command("dagger")
@click.option("--model", type=click.Path(exists=True, dir_okay=False), required=True,
              help="ONNX policy to run closed loop (from 'lyrn export').")
@click.option("--scenes", type=int, default=DaggerConfig.scenes, show_default=True, help="Number of scenes.")
@click.option("--starts-per-scene", type=int, default=DaggerConfig.starts_per_scene, show_default=True,
              help="Closed-loop trajectories per scene.")
@click.option("--max-time", type=float, default=DaggerConfig.max_time, show_default=True,
              help="Seconds of closed loop per trajectory.")
@click.option("--record-every", type=int, default=DaggerConfig.record_every, show_default=True,
              help="Frames between recorded states (50 Hz frames).")
@click.option("--min-dq", type=click.FloatRange(0), default=DaggerConfig.min_dq, show_default=True,
              help="rad: a state is recorded only once the arm has moved this much since the last record "
              "(any joint); 0 records an arm at rest every --record-every frames too, which weights the "
              "states where the policy sees no target and does not move.")
@click.option("--seed", type=int, default=DaggerConfig.seed, show_default=True,
              help="Base seed of the scenes (stream PURPOSE_DAGGER, disjoint from datagen and evaluation).")
@click.option("--mugs", type=(int, int), default=DaggerConfig.mugs, show_default=True,
              help="Mugs per scene, LO HI inclusive (1..4).")
@click.option("--move-prob", type=float, default=DaggerConfig.move_prob, show_default=True,
              help="Probability that a trajectory has its followed mug moved 10-20 cm mid-reach "
              "(the dynamic protocol's perturbation).")
@click.option("--profile", type=click.Choice(sorted(PROFILES)), default=DaggerConfig.profile,
              show_default=True,
              help="Scene options of this datagen profile: 'robust' adds empty scenes, look-alikes, the "
              "rendering camera's perturbation, wider light and colours, noise textures.")
@click.option("--empty-fraction", type=click.FloatRange(0, 1), default=None,
              help="Share of scenes without a mug (default: the profile's).")
@click.option("--lookalike-prob", type=click.FloatRange(0, 1), default=None,
              help="Share of scenes with 1-3 look-alikes, never targets (default: the profile's).")
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes.")
@executor_options
@click.option("--out", type=click.Path(file_okay=False), required=True,
              help="Dataset folder (created; resumed if it exists).")
def dagger_cmd(model, scenes, starts_per_scene, max_time, record_every, min_dq, seed, mugs, move_prob,
               profile, empty_fraction, lookalike_prob, workers, executor, address, out):
    """Run a trained policy closed loop and label the states it visits with the exact cLf (DAgger)."""
    from lyrn_runtime.policy import Policy, PolicyLoadError

    try:
        meta = Policy.load(model, threads=1).meta
    except PolicyLoadError as e:
        raise click.ClickException(str(e)) from None
    try:
        options = {k: v for k, v in (("empty_fraction", empty_fraction), ("lookalike_prob", lookalike_prob))
                   if v is not None}
        cfg = DaggerConfig.from_profile(
            profile, model=str(model), preset=meta.preset, model_sha256=file_sha256(model), scenes=scenes,
            starts_per_scene=starts_per_scene, max_time=max_time, record_every=record_every, min_dq=min_dq,
            seed=seed, mugs=tuple(mugs), move_prob=move_prob, **options,
        )
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    m = collect(cfg, out, executor=executor_from_options(executor, workers, address))
    g = m["generation"]
    click.echo(
        f"{m['counts']['samples']} closed-loop samples from {cfg.scenes * cfg.starts_per_scene} trajectories "
        f"in {g['seconds']:.0f} s ({workers} workers) -> {out}"
    )
