"""One scene's labelled samples (paper IV-B): ``SceneSampler`` with one simulator instance per worker.

Per scene (seeded by ``scene_seed(seed, index)``): 1-3 identical mugs plus clutter from the simulator's
scene sampler. Per sample: a reachable, collision-free start pose from ``sampling.sample_start_q``; one
instance picked at random; the cLf controller run kinematically (``q += dt * gain * u``, u clamped to
the joint speed limit) for a duration uniform in ``[0, T_max]``; at the end, the image (through the
shared ``preprocess``) and, for every instance, ``V``, ``u`` (``clf_control``, damped and bounded),
``T_base_goal``; ``J^T Q J`` at q; and the grid's ``ioc`` / ``owner`` maps.

The scene and image options (``datagen_config``) draw from seed streams of their own (the ``_*_TAG``
constants below), so the main stream (mugs, clutter, colours, start poses, rollouts) and with it every
sample of a config that leaves them off stays as it is.
"""

from __future__ import annotations

import numpy as np

from lyrn_runtime import kinematics as kin
from lyrn_runtime.lyapunov import DEFAULT_CLF, clf_control, jtqj
from lyrn_runtime.objects import mug_goal
from lyrn_runtime.pose_points import N_POINTS, control_points_input
from lyrn_runtime.preprocess import CropResize, preprocess
from lyrn_runtime.sim.camera import network_render_scale
from lyrn_runtime.sim.distractors import lookalike_corners, place_lookalikes
from lyrn_runtime.sim.scene_config import SceneConfig
from lyrn_train.datagen_config import DatagenConfig, RolloutConfig
from lyrn_train.degrade import apply_occluder, apply_sensor
from lyrn_train.labels import ioc_and_owner, mug_box_input, points_box_input
from lyrn_train.near_miss import draw_goal, near_miss_rng
from lyrn_train.presets import get_preset
from lyrn_train.sampling import PURPOSE_TRAIN, sample_start_q, scene_seed

_OPTIONS_TAG = 61  # a scene's options (empty or not, look-alikes or not): default_rng([scene seed, tag])
_LOOKALIKE_TAG = 62  # a training scene's look-alikes (the lookalikes shift draws from its own tag)
_IMAGE_TAG = 63  # a sample's image degradations: default_rng([scene seed, tag, sample index in the scene])
MAX_LOOKALIKES = 6  # rows of the lookalike_box record (LookalikeConfig.count's bound)

try:  # the optional C rollout (lyrn_train/_rollout.c): 71 % of a datagen worker's time in numpy
    from lyrn_train import _rollout as _rollout_c
except ImportError:  # not built (no C compiler at install time): the numpy loop
    _rollout_c = None

#: ``"c"`` when the compiled rollout is importable, else ``"numpy"``.
ROLLOUT_BACKEND = "c" if _rollout_c is not None else "numpy"
# the constants the C rollout reads: the UR5 DH table, the tcp, DEFAULT_CLF and the joint speed limit
_C_DH = np.ascontiguousarray(np.concatenate([kin.DH_D, kin.DH_A, kin.DH_ALPHA]), dtype=np.float64)
_C_TCP = np.ascontiguousarray(kin.T_FLANGE_TCP, dtype=np.float64)
_C_CLF = np.array([DEFAULT_CLF.sigma_threshold, DEFAULT_CLF.damping_max, DEFAULT_CLF.u_max,
                   DEFAULT_CLF.w_lateral, DEFAULT_CLF.w_axial], dtype=np.float64)
_C_QD_MAX = np.ascontiguousarray(kin.QD_MAX, dtype=np.float64)


def rollout(
    q0: np.ndarray, T_base_goal: np.ndarray, duration: float, cfg: RolloutConfig, backend: str | None = None
) -> np.ndarray:
    """Joint angles q (6,) rad after running the cLf controller kinematically for ``duration`` seconds:
    ``q += dt * clip(gain * u(q), -QD_MAX, QD_MAX)`` with ``u`` of ``clf_control`` (the mug's symmetry,
    ``DEFAULT_CLF``). ``backend``: ``"c"`` (``lyrn_train/_rollout.c``, the default where it is built;
    equal to the numpy loop to rounding), ``"numpy"`` or None (``ROLLOUT_BACKEND``)."""
    backend = ROLLOUT_BACKEND if backend is None else backend
    if backend not in ("c", "numpy"):
        raise ValueError(f"backend must be 'c' or 'numpy', got {backend!r}")
    n_steps = int(round(duration / cfg.dt))
    if backend == "c":
        if _rollout_c is None:
            raise RuntimeError("the C rollout (lyrn_train._rollout) is not built; reinstall with a C "
                               "compiler, or use backend='numpy'")
        q = np.array(q0, dtype=np.float64)  # a fresh C-contiguous copy, updated in place
        T = np.ascontiguousarray(T_base_goal, dtype=np.float64)
        _rollout_c.rollout(q, T, _C_DH, _C_TCP, _C_CLF, _C_QD_MAX, n_steps, float(cfg.dt), float(cfg.gain))
        return q
    q = np.array(q0, float)
    for _ in range(n_steps):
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
        self.rollout_backend = None  # "c", "numpy" or None (ROLLOUT_BACKEND): equal to rounding

    def _collides(self, q) -> bool:
        self.scene.set_q(q)
        return bool(self.scene.in_collision())

    def scene_samples(self, index: int) -> list[dict]:
        cfg = self.cfg
        seed = scene_seed(cfg.seed, index, PURPOSE_TRAIN)
        rng = np.random.default_rng(seed)
        n_mugs = int(rng.integers(cfg.mugs[0], cfg.mugs[1] + 1))
        sc = setup_scene(self.scene, cfg, seed, n_mugs, self.cr, self.preset, cfg.pose_labels)
        n_mugs, goals = sc["n_mugs"], sc["goals"]
        out = []
        for _ in range(cfg.samples_per_scene):
            for _try in range(cfg.max_sample_tries):
                q0 = sample_start_q(rng, cfg.start, self._collides, self.scene.calib.table_height)
                if q0 is None:
                    continue
                k = int(rng.integers(n_mugs)) if n_mugs else -1
                goal, offset = goals[max(k, 0)], None
                if cfg.near_miss.prob > 0:  # its own stream: the main one is the same with it off
                    goal, offset = draw_goal(goal, cfg.near_miss, near_miss_rng(seed, len(out), _try))
                q = rollout(q0, goal, rng.uniform(0.0, cfg.rollout.t_max), cfg.rollout, self.rollout_backend)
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
                if cfg.near_miss.prob > 0:  # the goal's offset from the followed mug's (m), NaN if none
                    s["near_miss"] = np.array([np.nan] * 3 if offset is None else offset, np.float32)
                out.append(s)
                break
        return out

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


def setup_scene(
    scene, opts, seed: int, n_mugs: int, cr: CropResize, preset, pose_labels: bool = False
) -> dict:
    """Reset ``scene`` to scene ``seed`` with ``n_mugs`` mugs (or none: ``opts.empty_fraction``) and the
    scene's look-alikes (``opts.lookalike_prob`` / ``lookalikes``); ``opts`` is a ``DatagenConfig`` or a
    ``dagger.DaggerConfig`` (``ioc_view``, ``scene``, ``k_max`` too). Returns ``n_mugs``, ``goals`` (the
    mugs', or one phantom goal for a scene without a mug), the ``ioc`` / ``owner`` maps, ``T_view`` (the
    camera the IoC boxes are projected through), ``record`` (the optional per-sample keys) and ``boxes``.
    The options draw from the scene's own stream, so the main stream (mugs, clutter, colours, start poses,
    rollouts) is the same as without them."""
    options = np.random.default_rng([seed, _OPTIONS_TAG])
    empty = bool(options.random() < opts.empty_fraction) if opts.empty_fraction > 0 else False
    lookalikes = bool(options.random() < opts.lookalike_prob) if opts.lookalike_prob > 0 else False
    scene.reset(seed, n_mugs=0 if empty else n_mugs)
    handles = []
    if lookalikes:
        handles = place_lookalikes(scene, opts.lookalikes, np.random.default_rng([seed, _LOOKALIKE_TAG]))
    calib = scene.camera.calib  # the calibration: the crop and the intrinsics
    T_render = calib.T_base_cam if scene.camera.T_base_cam is None else scene.camera.T_base_cam
    T_view = T_render if opts.ioc_view == "render" else calib.T_base_cam
    poses = scene.mug_poses()
    boxes = np.array([mug_box_input(calib.K, T_view, T, cr) for T in poses])
    ioc, owner = ioc_and_owner(boxes, preset.input_size, preset.grid)
    record = {}
    if opts.lookalike_prob > 0:
        la = np.full((MAX_LOOKALIKES, 4), np.nan, np.float32)
        for i, h in enumerate(handles):
            la[i] = points_box_input(calib.K, T_view, lookalike_corners(scene, h), cr)
        record["lookalike_box"] = la
    if pose_labels:
        record.update(pose_labels_of(calib.K, T_render, poses, cr, opts.k_max))
    if _moves_camera(opts.scene):
        record["camera_error"] = np.array(pose_error(calib.T_base_cam, T_render), np.float32)
    goals = scene.mug_goals() if poses else [phantom_goal(scene, options)]
    return {"n_mugs": len(poses), "goals": goals, "ioc": ioc, "owner": owner, "T_view": T_view,
            "record": record, "boxes": [b / preset.input_size for b in boxes]}


def phantom_goal(scene, rng: np.random.Generator) -> np.ndarray:
    """``T_base_goal`` of a mug pose drawn uniformly in the workspace (yaw included): where the rollouts
    of a scene without a mug head, so that its arm poses are those of a reach."""
    sc = scene.config
    xy, yaw = (rng.uniform(*sc.workspace_x), rng.uniform(*sc.workspace_y)), rng.uniform(-np.pi, np.pi)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = [xy[0], xy[1], scene.calib.table_height]
    return mug_goal(T)


def pose_labels_of(K, T_base_cam, poses: list, cr: CropResize, k_max: int) -> dict:
    """``T_base_mug`` (K, 4, 4) and ``keypoints`` (K, 9, 2) input px (the control points through the
    camera the frame is rendered from), NaN-padded to ``k_max``, and that camera's ``T_base_cam`` (4, 4)
    (the calibration's plus the scene's jitter: the pose network's accuracy is scored in its frame)."""
    T = np.full((k_max, 4, 4), np.nan, np.float32)
    kp = np.full((k_max, N_POINTS, 2), np.nan, np.float32)
    for k, T_base_mug in enumerate(poses):
        T[k] = T_base_mug
        kp[k] = control_points_input(K, T_base_cam, T_base_mug, cr)
    return {"T_base_mug": T, "keypoints": kp, "T_base_cam": np.asarray(T_base_cam, np.float32)}


def _moves_camera(sc: SceneConfig) -> bool:
    """Whether the scene config moves the rendering camera by more than the default jitter."""
    return any((sc.camera_perturb_pos, sc.camera_perturb_rot, sc.camera_offset_pos, sc.camera_offset_rot))


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation m) between two poses."""
    Ta, Tb = np.asarray(T_a, float), np.asarray(T_b, float)
    c = np.clip((np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c))), float(np.linalg.norm(Tb[:3, 3] - Ta[:3, 3]))
