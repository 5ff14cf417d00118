"""The simulated lab: UR5 + gripper on a table, 0-4 identical mugs, clutter, the calibrated camera.

Ready API (docs/DESIGN.md, stable):

    scene = SimScene(calib=None, gui=False, config=SceneConfig())   # one DIRECT client, reused
    scene.reset(seed, n_mugs=None, n_clutter=None)   # deterministic from seed (~ms: pooled bodies)
    scene.mug_poses() -> list[(4,4)] T_base_mug      scene.mug_goals() -> list[(4,4)] T_base_goal
    scene.set_q(q (6,) rad) / scene.get_q() -> (6,)  # kinematic reset / read of the arm joints
    scene.in_collision() -> bool                     # arm or gripper vs table, mugs, clutter, itself
    scene.render(scale) -> (H,W,3) uint8 BGR         # full calibrated frame (1280x768 * scale)
    scene.camera.crop_frame(cr) -> (H,W,3) uint8 BGR # only the crop rendered, at cr.input_size (camera.py)
    scene.camera (SimCamera: .calib, .read() -> (frame_bgr, t)), scene.move_mug(i, T_base_mug)
    h = scene.add_object(kind, T_base_obj, size=None, rgba=..., handle=False)  # not a mug (OBJECT_KINDS)
    scene.remove_object(h); scene.objects -> {handle: AddedObject}   # added objects go on the next reset
    scene.mug_colors() -> list[rgba]                 # the active mugs' colours
    scene.mug_color() -> rgba                        # their colour, drawn also without a mug (look-alikes)
    scene.client, scene.robot_id, scene.flange_link, scene.p (the pybullet module)
    scene.step(n=1) advances physics by n steps of config.time_step (scene.time in s)

The robot stands on the table (table top z = ``calib.table_height``, 0 in the default file). Bodies are
created once and pooled: a reset moves the active mugs and distractors into the workspace, parks the
others far away (outside the camera frustum, on a hidden plate) and re-randomises colours, textures,
lighting and the camera pose jitter. Everything random comes from ``np.random.default_rng(seed)``.

Each randomisation factor is a ``SceneConfig`` option of its own: a switch (``randomize_colors``,
``randomize_texture``, ``randomize_light``, ``randomize_camera``; ``randomize`` turns them all off) and its
sampling range (``mug_hue`` ... ``light_specular``, ``camera_jitter_*``; a range of zero width fixes the
factor). The draws are made in the same order whatever the options, so a seed maps to the same scene
whichever factors are switched off, and the defaults give the same frames as a scene with no options
(tests/sim/test_scene.py holds their hashes). Options that are not randomisation draw from streams of
their own (``default_rng([seed, tag])``), so they leave the default stream alone: a fixed rendering-camera
error (``camera_offset_pos`` / ``camera_offset_rot``: the camera the frames come from, not the
calibration the runtime reads), a per-scene perturbation of that camera of random size up to a bound
(``camera_perturb_pos`` / ``camera_perturb_rot``: training data tolerant to calibration error), mugs at
the workspace's edge (``mug_edge_band``) or close together (``mug_max_gap``), noise textures on the
table, floor, wall and distractors (``noise_textures``, under ``randomize_texture``). ``lyrn_train.shifts``
builds its distribution shifts from these options and from ``add_object``; ``lyrn_train.datagen`` its
training scenes (``DatagenConfig.scene``).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb
import pybullet_data

from lyrn_runtime.calibration_file import Calibration
from lyrn_runtime.calibration_file import load as load_calibration
from lyrn_runtime.kinematics import Q_HOME
from lyrn_runtime.objects import MUG, mug_goal
from lyrn_runtime.sim.camera import Lighting, SimCamera
from lyrn_runtime.sim.distractors import OBJECT_KINDS, default_object_size, object_parts
from lyrn_runtime.sim.gripper import (
    FINGER_LEN,
    FINGER_NAMES,
    FINGER_THICK,
    FINGER_WIDTH,
    FingerDrive,
    box_obj,
    gripper_urdf_links,
)
from lyrn_runtime.sim.mug import MAX_COMPOUND, MUG_FRICTION, MugModel
from lyrn_runtime.sim.scene_config import MAX_MUGS, SceneConfig
from lyrn_runtime.sim.ur5 import ARM_JOINTS, robot_urdf
from lyrn_runtime.sim.util import pose_to_pq, pq_to_pose

PARK_X = 30.0  # m, where unused bodies wait (far outside the view)
_CAMERA_OFFSET_TAG = 31  # the rendering-camera error's stream: default_rng([scene seed, tag])
_PLACEMENT_TAG = 37  # the stream of mug placements under mug_edge_band / mug_max_gap
_CAMERA_PERTURB_TAG = 47  # the rendering camera's per-scene perturbation: default_rng([scene seed, tag])
_TEXTURE_TAG = 53  # the noise textures' draws (noise_textures)

#: Distractors from pybullet_data (none of them mugs): (urdf, globalScaling, copies in the pool).
CLUTTER = (
    ("cube_small.urdf", 1.0, 2),
    ("sphere_small.urdf", 1.0, 1),
    ("duck_vhacd.urdf", 0.9, 2),
    ("lego/lego.urdf", 2.0, 2),
    ("jenga/jenga.urdf", 0.8, 2),
    ("domino/domino.urdf", 1.5, 2),
    ("teddy_vhacd.urdf", 0.6, 1),
    ("random_urdfs/000/000.urdf", 1.0, 1),
    ("random_urdfs/001/001.urdf", 1.0, 1),
    ("random_urdfs/002/002.urdf", 1.0, 1),
    ("random_urdfs/003/003.urdf", 1.0, 1),
)


@dataclass
class _Clutter:
    body: int
    radius: float  # m, footprint radius (from the AABB)
    z0: float  # m, base height that puts the object's bottom on the table at identity orientation
    rgba: tuple


_OBJECT_MASS = 0.25  # kg


@dataclass
class AddedObject:
    """An object added with ``SimScene.add_object``: its body, kind, ``(radius, height)`` m and colour."""

    body: int
    kind: str
    size: tuple
    rgba: tuple
    handle: bool
    radius: float  # m, footprint radius about its axis (from the AABB, handle included)
    z_com: float  # m, centre of mass above the bottom face (the body's base frame)


def _cache_dir() -> Path:
    d = Path(os.environ.get("LYRN_SIM_CACHE", Path(tempfile.gettempdir()) / f"lyrn_sim_{os.getuid()}"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _write_once(name: str, text: str, suffix: str = ".urdf") -> Path:
    """Write ``text`` to a content-addressed file in the cache folder (atomic) and return its path."""
    path = _cache_dir() / f"{name}_{hashlib.sha1(text.encode()).hexdigest()[:12]}{suffix}"
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return path


def _make_textures(n: int = 8) -> list[Path]:
    """Procedural table textures (wood-like stripes, checkers, noise), written once to the cache."""
    import cv2

    rng = np.random.default_rng(1234)
    out = []
    for i in range(n):
        path = _cache_dir() / f"table_tex_{i}.png"
        out.append(path)
        if path.exists():
            continue
        yy, xx = np.mgrid[0:256, 0:256] / 256.0
        base = rng.uniform(60, 220, 3)
        if i % 3 == 0:  # stripes
            f = rng.uniform(8, 40)
            v = 0.5 + 0.5 * np.sin(2 * np.pi * f * (yy + 0.05 * np.sin(2 * np.pi * 3 * xx)))
        elif i % 3 == 1:  # checkers
            k = int(rng.integers(4, 16))
            v = ((np.floor(xx * k) + np.floor(yy * k)) % 2).astype(float)
        else:  # blotchy noise
            v = cv2.resize(rng.uniform(0, 1, (8, 8)), (256, 256), interpolation=cv2.INTER_CUBIC)
        img = base[None, None, :] * (0.75 + 0.25 * v[..., None]) + rng.normal(0, 6, (256, 256, 3))
        tmp = path.with_suffix(f".{os.getpid()}.tmp.png")
        cv2.imwrite(str(tmp), np.clip(img, 0, 255).astype(np.uint8))
        os.replace(tmp, path)
    return out


def _make_noise_textures(n: int = 12) -> list[Path]:
    """Procedural noise textures (fractal value noise between two colours, in places speckled or
    banded), content-addressed in the cache folder."""
    import cv2

    rng = np.random.default_rng(4321)
    out = []
    for i in range(n):
        v = np.zeros((256, 256))
        for octave, res in enumerate((4, 8, 16, 32, 64)):
            grid = rng.uniform(0, 1, (res, res))
            v += 0.55**octave * cv2.resize(grid, (256, 256), interpolation=cv2.INTER_CUBIC)
        v = (v - v.min()) / max(v.max() - v.min(), 1e-9)
        if i % 3 == 1:  # banded (marble-like)
            v = 0.5 + 0.5 * np.sin(2 * np.pi * (rng.uniform(2, 8) * v + rng.uniform(0, 1)))
        a, b = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
        img = a[None, None, :] + (b - a)[None, None, :] * v[..., None]
        if i % 3 == 2:  # speckle
            img += rng.normal(0, 25, (256, 256, 1))
        ok, buf = cv2.imencode(".png", np.clip(img, 0, 255).astype(np.uint8))
        path = _cache_dir() / f"noise_tex_{hashlib.sha1(buf.tobytes()).hexdigest()[:12]}.png"
        if not path.exists():
            tmp = path.with_suffix(f".{os.getpid()}.tmp.png")
            tmp.write_bytes(buf.tobytes())
            os.replace(tmp, path)
        out.append(path)
    return out


class SimScene:
    """One PyBullet client holding the lab; ``reset`` re-samples it deterministically from a seed."""

    def __init__(
        self, calib: Calibration | None = None, gui: bool = False, config: SceneConfig | None = None
    ):
        self.p = pb
        self.config = config or SceneConfig()
        self.calib = calib if calib is not None else load_calibration()
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        self.time = 0.0
        self.seed: int | None = None
        self._build_static()
        self._build_robot()
        self._build_pools()
        self.camera = SimCamera(self.calib, pb, self.client, clock=lambda: self.time)
        self.reset(0)

    # --- construction (once) -------------------------------------------------------------------
    def _build_static(self) -> None:
        c, cfg = self.client, self.config
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=cfg.time_step, numSolverIterations=cfg.solver_iterations, physicsClientId=c
        )
        zt = self.calib.table_height
        half = [0.8, 0.75, 0.03]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        self.table_id = pb.createMultiBody(
            0, col, vis, basePosition=[0, -0.35, zt - half[2]], physicsClientId=c
        )
        pb.changeDynamics(self.table_id, -1, lateralFriction=0.8, physicsClientId=c)
        fvis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[4, 4, 0.01], physicsClientId=c)
        self.floor_id = pb.createMultiBody(0, -1, fvis, basePosition=[0, 0, zt - 0.75], physicsClientId=c)
        wvis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[4, 0.01, 2], physicsClientId=c)
        self.wall_id = pb.createMultiBody(0, -1, wvis, basePosition=[0, -2.5, zt], physicsClientId=c)
        pcol = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[3, 3, 0.05], physicsClientId=c)
        self.park_id = pb.createMultiBody(0, pcol, -1, basePosition=[PARK_X, 0, zt - 0.05], physicsClientId=c)
        self.textures = [pb.loadTexture(str(t), physicsClientId=c) for t in _make_textures()]
        noise = _make_noise_textures() if cfg.noise_textures else []
        self.noise_textures = [pb.loadTexture(str(t), physicsClientId=c) for t in noise]

    def _build_robot(self) -> None:
        c = self.client
        finger = _write_once("finger", box_obj((FINGER_THICK, FINGER_WIDTH, FINGER_LEN)), ".obj")
        urdf = _write_once("lyrn_ur5", robot_urdf(gripper_urdf_links("flange", str(finger))))
        flags = pb.URDF_USE_SELF_COLLISION | pb.URDF_USE_INERTIA_FROM_FILE
        self.robot_id = pb.loadURDF(
            str(urdf), [0, 0, self.calib.table_height], useFixedBase=True, flags=flags, physicsClientId=c
        )
        names = {
            pb.getJointInfo(self.robot_id, j, physicsClientId=c)[1].decode(): j
            for j in range(pb.getNumJoints(self.robot_id, physicsClientId=c))
        }
        self.links = {
            pb.getJointInfo(self.robot_id, j, physicsClientId=c)[12].decode(): j
            for j in range(pb.getNumJoints(self.robot_id, physicsClientId=c))
        }
        self.arm_joints = [names[n] for n in ARM_JOINTS]
        self.finger_joints = tuple(names[f"{n}_joint"] for n in FINGER_NAMES)
        self.flange_link = self.links["flange"]
        self.gripper = FingerDrive(pb, c, self.robot_id, self.finger_joints)
        # self-collision pairs checked by in_collision (physics uses the same filter)
        chain = [-1] + self.arm_joints + [self.flange_link, self.links["gripper_palm"], *self.finger_joints]
        order = {link: i for i, link in enumerate(chain)}
        tool = {self.flange_link, self.links["gripper_palm"], *self.finger_joints}
        self.self_pairs = []
        for a in chain:
            for b in chain:
                if order[a] >= order[b]:
                    continue
                skip = (
                    order[b] - order[a] < 2
                    or (a in tool and b in tool)
                    or (a == self.arm_joints[5] and b in tool)
                )
                if skip:
                    pb.setCollisionFilterPair(self.robot_id, self.robot_id, a, b, 0, physicsClientId=c)
                else:
                    self.self_pairs.append((a, b))
        for j in range(-1, pb.getNumJoints(self.robot_id, physicsClientId=c)):
            pb.changeDynamics(self.robot_id, j, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
        for j in self.finger_joints:
            pb.changeDynamics(self.robot_id, j, lateralFriction=2.0, physicsClientId=c)

    def _build_pools(self) -> None:
        c = self.client
        self.mug_model = MugModel(pb, c)
        self.mug_pool = [self.mug_model.create(self._park_pose(i)) for i in range(MAX_MUGS)]
        self.clutter_pool: list[_Clutter] = []
        for name, scale, copies in CLUTTER:
            for _ in range(copies):
                k = len(self.clutter_pool)
                body = pb.loadURDF(name, [0, 0, 0], globalScaling=scale, physicsClientId=c)
                lo, hi = pb.getAABB(body, -1, physicsClientId=c)
                radius = 0.5 * float(np.hypot(hi[0] - lo[0], hi[1] - lo[1]))
                rgba = tuple(pb.getVisualShapeData(body, physicsClientId=c)[0][7])
                self.clutter_pool.append(_Clutter(body, radius, -lo[2] + 1e-4, rgba))
                pos, quat = pose_to_pq(self._park_pose(MAX_MUGS + k))
                pb.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=c)
        self.active_mugs: list[int] = []
        self.active_clutter: list[_Clutter] = []
        self.objects: dict[int, AddedObject] = {}  # add_object's, by handle
        self._object_shapes: dict[tuple, tuple[int, int]] = {}
        self._mug_rgba: tuple = (0.85, 0.85, 0.85, 1.0)

    def _park_pose(self, k: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = [PARK_X + 0.3 * (k % 8), 0.3 * (k // 8), self.calib.table_height + 0.001]
        return T

    # --- sampling ------------------------------------------------------------------------------
    def reset(self, seed: int, n_mugs: int | None = None, n_clutter: int | None = None) -> None:
        """Rebuild the scene deterministically from ``seed``; the arm goes to ``Q_HOME``, gripper closed.
        Objects added with ``add_object`` are removed. ``n_mugs`` may be 0 (a scene without a mug)."""
        cfg = self.config
        for h in list(self.objects):
            self.remove_object(h)
        rng = np.random.default_rng(seed)
        n_mugs = int(rng.integers(cfg.n_mugs[0], cfg.n_mugs[1] + 1)) if n_mugs is None else int(n_mugs)
        n_clutter = (
            int(rng.integers(cfg.n_clutter[0], cfg.n_clutter[1] + 1)) if n_clutter is None else int(n_clutter)
        )
        if not (0 <= n_mugs <= MAX_MUGS):
            raise ValueError(f"n_mugs must be in [0, {MAX_MUGS}], got {n_mugs}")
        if not (0 <= n_clutter <= 6):
            raise ValueError(f"n_clutter must be in [0, 6], got {n_clutter}")
        self.seed, self.time = seed, 0.0
        self.camera.reset()  # its cached frame belongs to the previous scene and clock
        footprints: list[tuple[np.ndarray, float]] = []  # (centre (2,), radius)
        shaped = cfg.mug_edge_band > 0 or cfg.mug_max_gap > 0
        mug_rng = np.random.default_rng([seed, _PLACEMENT_TAG]) if shaped else rng
        mug_T: list[np.ndarray] = []
        for _ in range(n_mugs):
            mug_T.append(self._sample_mug(mug_rng, footprints, [T[:2, 3] for T in mug_T]))
        chosen = rng.choice(len(self.clutter_pool), size=n_clutter, replace=False) if n_clutter else []
        clutter_T = []
        for k in chosen:
            T = self._sample_clutter(rng, self.clutter_pool[k], footprints)
            if T is not None:
                clutter_T.append((self.clutter_pool[k], T))
        self.active_mugs = self.mug_pool[:n_mugs]
        for i, body in enumerate(self.mug_pool):
            self._place(
                body,
                mug_T[i] @ np.linalg.inv(self.mug_model.T_com_mug)
                if i < n_mugs
                else self._park_pose(i) @ np.linalg.inv(self.mug_model.T_com_mug),
            )
        self.active_clutter = [cl for cl, _ in clutter_T]
        active = {cl.body for cl in self.active_clutter}
        for k, cl in enumerate(self.clutter_pool):
            if cl.body not in active:
                self._place(cl.body, self._park_pose(MAX_MUGS + k) @ _tz(cl.z0))
        for cl, T in clutter_T:
            self._place(cl.body, T)
        self._randomize(rng)
        self._hide_parked()
        self.set_q(Q_HOME)
        self.gripper.reset_closed()

    def _sample_mug(self, rng: np.random.Generator, footprints: list, placed: list) -> np.ndarray:
        """A mug pose clear of ``footprints`` (extended with its own); ``placed``: the centres (2,) of the
        mugs before it, which ``mug_max_gap`` keeps it close to."""
        cfg, ro = self.config, MUG.outer_radius
        rh = MUG.handle_width  # handle footprint: a disc at the handle's middle
        (x0, x1), (y0, y1) = cfg.workspace_x, cfg.workspace_y
        for _ in range(2000):
            if cfg.mug_max_gap > 0 and placed:  # beside one of the mugs before it, body to body in the gap
                a, d = rng.uniform(-np.pi, np.pi), 2 * ro + rng.uniform(cfg.gap, cfg.mug_max_gap)
                xy = placed[int(rng.integers(len(placed)))] + d * np.array([np.cos(a), np.sin(a)])
            else:
                xy = np.array([rng.uniform(*cfg.workspace_x), rng.uniform(*cfg.workspace_y)])
            yaw = rng.uniform(-np.pi, np.pi)
            if not (x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1):
                continue
            edge = min(xy[0] - x0, x1 - xy[0], xy[1] - y0, y1 - xy[1])
            if cfg.mug_edge_band > 0 and edge > cfg.mug_edge_band:
                continue
            hxy = xy + (ro + MUG.handle_reach / 2) * np.array([np.cos(yaw), np.sin(yaw)])
            discs = [(xy, ro), (hxy, rh)]
            if all(np.linalg.norm(a - b) >= ra + rb + cfg.gap for a, ra in discs for b, rb in footprints):
                footprints.extend(discs)
                return _planar_pose(xy, yaw, self.calib.table_height)
        raise RuntimeError("could not place the mugs without overlap (workspace too small for the count)")

    def _sample_clutter(self, rng: np.random.Generator, cl: _Clutter, footprints: list) -> np.ndarray | None:
        cfg = self.config
        for _ in range(200):
            xy = np.array([rng.uniform(*cfg.clutter_x), rng.uniform(*cfg.clutter_y)])
            if np.linalg.norm(xy) < 0.22 + cl.radius:  # keep clear of the robot base
                continue
            if all(np.linalg.norm(xy - b) >= cl.radius + rb + cfg.gap for b, rb in footprints):
                footprints.append((xy, cl.radius))
                T = _planar_pose(xy, rng.uniform(-np.pi, np.pi), self.calib.table_height)
                return T @ _tz(cl.z0)
        return None

    def _place(self, body: int, T_com: np.ndarray) -> None:
        pos, quat = pose_to_pq(T_com)
        self.p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=self.client)
        self.p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    def _randomize(self, rng: np.random.Generator) -> None:
        """Colours, table texture, lighting and camera pose jitter, each by its switch and range (drawn
        even when off, in the same order, for stable seeds), then the rendering camera's fixed error."""
        cfg = self.config
        draws = {
            "mug": _hsv_rgba(rng.uniform(*cfg.mug_hue), rng.uniform(*cfg.mug_saturation),
                             rng.uniform(*cfg.mug_value)),
            "table": _hsv_rgba(rng.uniform(0, 1), rng.uniform(0.0, 0.4), rng.uniform(0.55, 1.0)),
            "tex": int(rng.integers(-1, len(self.textures))),
            "floor": _hsv_rgba(rng.uniform(0, 1), rng.uniform(0, 0.5), rng.uniform(0.2, 0.8)),
            "wall": _hsv_rgba(rng.uniform(0, 1), rng.uniform(0, 0.3), rng.uniform(0.4, 0.95)),
            "arm": rng.uniform(0.55, 0.85),
            "clutter": [
                _hsv_rgba(rng.uniform(0, 1), rng.uniform(0.3, 1), rng.uniform(0.3, 1)) for _ in range(6)
            ],
            "light_dir": (rng.uniform(*cfg.light_dir_xy), rng.uniform(*cfg.light_dir_xy),
                          rng.uniform(*cfg.light_dir_z)),
            "light_col": tuple(rng.uniform(*cfg.light_color, 3)),
            "ambient": rng.uniform(*cfg.light_ambient),
            "diffuse": rng.uniform(*cfg.light_diffuse),
            "specular": rng.uniform(*cfg.light_specular),
            "cam_dp": rng.normal(0, cfg.camera_jitter_pos, 3),
            "cam_dr": rng.normal(0, cfg.camera_jitter_rot, 3),
        }
        on = cfg.randomize
        self._apply_colors(draws if on and cfg.randomize_colors else None,
                           draws["tex"] if on and cfg.randomize_texture else -1)
        if on and cfg.randomize_texture and cfg.noise_textures:
            self._apply_noise_textures(np.random.default_rng([int(self.seed), _TEXTURE_TAG]))
        if on and cfg.randomize_light:
            self.camera.lighting = Lighting(draws["light_dir"], draws["light_col"], draws["ambient"],
                                            draws["diffuse"], draws["specular"], cfg.shadows)
        else:
            self.camera.lighting = Lighting(shadow=cfg.shadows)
        self.camera.T_base_cam = self._render_pose(draws if on and cfg.randomize_camera else None)

    def _render_pose(self, draws: dict | None) -> np.ndarray | None:
        """The pose the frames are rendered from: the calibration pose with the jitter of ``draws`` (None:
        none), then the perturbation (an angle uniform in ``[0, camera_perturb_rot]`` about a random axis
        through the camera centre and a distance uniform in ``[0, camera_perturb_pos]`` along a random
        direction) and the fixed error (``camera_offset_rot`` and ``camera_offset_pos``, random axis and
        direction), each from a stream of the scene's own; None when it is the calibration pose itself."""
        cfg = self.config
        moves = (cfg.camera_offset_pos, cfg.camera_offset_rot, cfg.camera_perturb_pos, cfg.camera_perturb_rot)
        if draws is None and not any(moves):
            return None
        from scipy.spatial.transform import Rotation

        T = np.array(self.calib.T_base_cam)
        if draws is not None:
            T[:3, :3] = Rotation.from_rotvec(draws["cam_dr"]).as_matrix() @ T[:3, :3]
            T[:3, 3] += draws["cam_dp"]
        if cfg.camera_perturb_pos or cfg.camera_perturb_rot:
            r = np.random.default_rng([int(self.seed), _CAMERA_PERTURB_TAG])
            axis, direction = (v / np.linalg.norm(v) for v in r.normal(size=(2, 3)))
            angle, distance = r.uniform(0.0, cfg.camera_perturb_rot), r.uniform(0.0, cfg.camera_perturb_pos)
            T[:3, :3] = Rotation.from_rotvec(angle * axis).as_matrix() @ T[:3, :3]
            T[:3, 3] += distance * direction
        if cfg.camera_offset_pos or cfg.camera_offset_rot:
            r = np.random.default_rng([int(self.seed), _CAMERA_OFFSET_TAG])
            axis, direction = (v / np.linalg.norm(v) for v in r.normal(size=(2, 3)))
            T[:3, :3] = Rotation.from_rotvec(cfg.camera_offset_rot * axis).as_matrix() @ T[:3, :3]
            T[:3, 3] += cfg.camera_offset_pos * direction
        return T

    def _hide_parked(self) -> None:
        """Make the parked bodies transparent: TinyRenderer skips bodies of alpha 0, and although the parked
        ones lie outside the view it transforms their vertices on every frame (2.3 ms of a 13 ms frame at
        224x134 with the full pool; the pixels are the same). ``_apply_colors`` restores the active ones."""
        pb_, c = self.p, self.client
        for body in self.mug_pool[len(self.active_mugs) :]:
            self.mug_model.set_color(body, (1.0, 1.0, 1.0, 0.0))
        active = {cl.body for cl in self.active_clutter}
        for cl in self.clutter_pool:
            if cl.body not in active:
                pb_.changeVisualShape(cl.body, -1, rgbaColor=(1.0, 1.0, 1.0, 0.0), physicsClientId=c)

    def _apply_noise_textures(self, rng: np.random.Generator) -> None:
        """``noise_textures``: the table's texture drawn again from the table and noise textures (or plain),
        a noise texture on the floor, the wall and each active distractor (tinted by its colour). Mugs and
        added objects stay plain."""
        pb_, c, pool = self.p, self.client, self.noise_textures
        table = self.textures + pool
        k = int(rng.integers(-1, len(table)))
        tex = table[k] if k >= 0 else -1
        pb_.changeVisualShape(self.table_id, -1, textureUniqueId=tex, physicsClientId=c)
        for body in [self.floor_id, self.wall_id] + [cl.body for cl in self.active_clutter]:
            pb_.changeVisualShape(body, -1, textureUniqueId=pool[int(rng.integers(len(pool)))],
                                  physicsClientId=c)

    def _apply_colors(self, d: dict | None, tex: int) -> None:
        """The colours of ``d`` (None: the fixed ones) and the table texture ``tex`` (-1: plain)."""
        pb_, c = self.p, self.client
        mug = d["mug"] if d else (0.85, 0.85, 0.85, 1.0)
        self._mug_rgba = tuple(float(v) for v in mug)
        for body in self.mug_pool:
            self.mug_model.set_color(body, mug)
        pb_.changeVisualShape(
            self.table_id,
            -1,
            rgbaColor=d["table"] if d else (0.8, 0.7, 0.55, 1.0),
            textureUniqueId=self.textures[tex] if tex >= 0 else -1,
            physicsClientId=c,
        )
        pb_.changeVisualShape(
            self.floor_id, -1, rgbaColor=d["floor"] if d else (0.4, 0.4, 0.4, 1), physicsClientId=c
        )
        pb_.changeVisualShape(
            self.wall_id, -1, rgbaColor=d["wall"] if d else (0.8, 0.8, 0.8, 1), physicsClientId=c
        )
        g = d["arm"] if d else 0.7
        for j in self.arm_joints:
            pb_.changeVisualShape(self.robot_id, j, rgbaColor=(g, g + 0.01, g + 0.03, 1.0), physicsClientId=c)
        for k, cl in enumerate(self.active_clutter):
            rgba = d["clutter"][k] if d else cl.rgba
            pb_.changeVisualShape(cl.body, -1, rgbaColor=rgba, physicsClientId=c)

    # --- state -----------------------------------------------------------------------------------
    def mug_poses(self) -> list[np.ndarray]:
        """``T_base_mug`` (4,4) of every active mug (mug frame: centre of the bottom face, z up)."""
        out = []
        for body in self.active_mugs:
            pos, quat = self.p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            out.append(pq_to_pose(pos, quat) @ self.mug_model.T_com_mug)
        return out

    def mug_goals(self) -> list[np.ndarray]:
        """``T_base_goal`` (4,4) of every active mug (``objects.mug_goal``)."""
        return [mug_goal(T) for T in self.mug_poses()]

    def mug_colors(self) -> list[tuple]:
        """RGBA of every active mug (all mugs of a scene share one colour)."""
        return [self._mug_rgba for _ in self.active_mugs]

    def mug_color(self) -> tuple:
        """RGBA of the scene's mugs, drawn also for a scene without a mug (the look-alikes' colour)."""
        return self._mug_rgba

    def clutter_footprints(self) -> list[tuple[np.ndarray, float]]:
        """``(xy (2,) m, radius m)`` of every active distractor and added object where it stands now (base
        frame)."""
        out = []
        radii = [(cl.body, cl.radius) for cl in self.active_clutter]
        radii += [(h, o.radius) for h, o in self.objects.items()]
        for body, radius in radii:
            pos, _ = self.p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            out.append((np.array(pos[:2], float), float(radius)))
        return out

    def distractor_bodies(self) -> list[int]:
        """PyBullet bodies of the active distractors and the added objects (everything on the table that is
        not a mug)."""
        return [cl.body for cl in self.active_clutter] + list(self.objects)

    # --- added objects ---------------------------------------------------------------------------
    def add_object(self, kind: str, T_base_obj: np.ndarray, size: tuple | None = None,
                   rgba: tuple = (0.85, 0.85, 0.85, 1.0), handle: bool = False) -> int:
        """Add an object of ``kind`` (``OBJECT_KINDS``, shapes in ``object_parts``) standing at
        ``T_base_obj`` (centre of its bottom face, z up), ``size = (radius, height)`` m (default
        ``default_object_size``), colour ``rgba``; returns its handle. It is a dynamic body (0.25 kg) that
        the arm, the mugs and the rest collide with, reported by ``collisions()`` as ``object<handle>``
        and listed by ``clutter_footprints`` and ``distractor_bodies``; it is never a mug (not in
        ``mug_poses`` / ``mug_goals``). It stays until ``remove_object`` or the next ``reset``."""
        size = default_object_size(kind) if size is None else (float(size[0]), float(size[1]))
        if len(rgba) != 4 or not all(0.0 <= float(v) <= 1.0 for v in rgba):
            raise ValueError(f"rgba must be 4 values in [0, 1], got {rgba}")
        T = np.asarray(T_base_obj, float)
        if T.shape != (4, 4):
            raise ValueError(f"T_base_obj must be (4, 4), got {T.shape}")
        z_com = size[1] / 2
        col, vis = self._object_shape(kind, size, bool(handle), z_com)
        pos, quat = pose_to_pq(T @ _tz(z_com))
        pb_, c = self.p, self.client
        body = pb_.createMultiBody(_OBJECT_MASS, col, vis, basePosition=pos, baseOrientation=quat,
                                   physicsClientId=c)
        pb_.changeDynamics(body, -1, lateralFriction=MUG_FRICTION, physicsClientId=c)
        pb_.changeVisualShape(body, -1, rgbaColor=[float(v) for v in rgba], physicsClientId=c)
        lo, hi = pb_.getAABB(body, -1, physicsClientId=c)
        radius = float(np.max(np.abs(np.array([lo[:2], hi[:2]]) - np.array(pos[:2]))) * np.sqrt(2))
        self.objects[body] = AddedObject(body, kind, size, tuple(float(v) for v in rgba), bool(handle),
                                         radius, z_com)
        return body

    def remove_object(self, handle: int) -> None:
        """Remove an object added with ``add_object``."""
        if handle not in self.objects:
            raise KeyError(f"no added object with handle {handle}")
        del self.objects[handle]
        self.p.removeBody(handle, physicsClientId=self.client)

    def object_pose(self, handle: int) -> np.ndarray:
        """``T_base_obj`` (4,4) of an added object where it stands now (centre of its bottom face)."""
        pos, quat = self.p.getBasePositionAndOrientation(handle, physicsClientId=self.client)
        return pq_to_pose(pos, quat) @ _tz(-self.objects[handle].z_com)

    def _object_shape(self, kind: str, size: tuple, handle: bool, z_com: float) -> tuple[int, int]:
        """(collision, visual) compound of ``object_parts``, created once per kind, size and handle."""
        key = (kind, size, handle)
        if key not in self._object_shapes:
            parts = object_parts(kind, size[0], size[1], handle)
            assert len(parts) <= MAX_COMPOUND
            pb_, c = self.p, self.client
            kw = dict(
                shapeTypes=[pb_.GEOM_CYLINDER if k == "cyl" else pb_.GEOM_BOX for k, *_ in parts],
                radii=[d[0] if k == "cyl" else 0.0 for k, d, *_ in parts],
                lengths=[d[1] if k == "cyl" else 0.0 for k, d, *_ in parts],
                halfExtents=[list(d) if k == "box" else [0.0, 0.0, 0.0] for k, d, *_ in parts],
                physicsClientId=c,
            )
            pos = [[x, y, z - z_com] for _, _, (x, y, z), _ in parts]
            quat = [list(q) for *_, q in parts]
            col = pb_.createCollisionShapeArray(collisionFramePositions=pos, collisionFrameOrientations=quat,
                                                **kw)
            vis = pb_.createVisualShapeArray(visualFramePositions=pos, visualFrameOrientations=quat, **kw)
            self._object_shapes[key] = (col, vis)
        return self._object_shapes[key]

    def move_mug(self, i: int, T_base_mug: np.ndarray) -> None:
        """Teleport active mug ``i`` to ``T_base_mug`` (velocity zeroed)."""
        if not (0 <= i < len(self.active_mugs)):
            raise IndexError(f"mug index {i} out of range [0, {len(self.active_mugs)})")
        self._place(
            self.active_mugs[i], np.asarray(T_base_mug, float) @ np.linalg.inv(self.mug_model.T_com_mug)
        )

    def set_q(self, q: np.ndarray) -> None:
        """Kinematic reset of the six arm joints to ``q`` (6,) rad, zero velocity."""
        q = np.asarray(q, float)
        if q.shape != (6,):
            raise ValueError(f"q must have shape (6,), got {q.shape}")
        for j, qi in zip(self.arm_joints, q, strict=True):
            self.p.resetJointState(self.robot_id, j, float(qi), 0.0, physicsClientId=self.client)

    def get_q(self) -> np.ndarray:
        """Arm joint angles (6,) rad."""
        states = self.p.getJointStates(self.robot_id, self.arm_joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def get_qd(self) -> np.ndarray:
        states = self.p.getJointStates(self.robot_id, self.arm_joints, physicsClientId=self.client)
        return np.array([s[1] for s in states])

    def collisions(self, include_objects: bool = True) -> list[str]:
        """Names of what the arm or gripper touches (closer than ``config.collision_margin``)."""
        pb_, c, r, m = self.p, self.client, self.robot_id, self.config.collision_margin
        hits = []
        others = [("table", self.table_id)]
        if include_objects:
            others += [(f"mug{i}", b) for i, b in enumerate(self.active_mugs)]
            others += [(f"clutter{i}", cl.body) for i, cl in enumerate(self.active_clutter)]
            others += [(f"object{h}", h) for h in self.objects]
        for name, body in others:
            pts = pb_.getClosestPoints(r, body, m, physicsClientId=c)
            if any(p[3] != -1 or name != "table" for p in pts):  # the base stands on the table
                hits.append(name)
        for a, b in self.self_pairs:
            if pb_.getClosestPoints(r, r, m, linkIndexA=a, linkIndexB=b, physicsClientId=c):
                hits.append(f"self:{a}-{b}")
        return hits

    def in_collision(self) -> bool:
        """True when the arm or gripper touches the table, a mug, a distractor, an added object or
        itself."""
        return bool(self.collisions())

    def render(self, scale: float = 1.0) -> np.ndarray:
        """Full frame of the calibrated camera at ``scale`` of its size, (H, W, 3) uint8 BGR."""
        return self.camera.render(scale)

    def step(self, n: int = 1) -> None:
        """Advance physics by ``n`` steps of ``config.time_step``."""
        for _ in range(n):
            self.p.stepSimulation(physicsClientId=self.client)
            self.time += self.config.time_step

    def close(self) -> None:
        if self.client is not None and self.p.isConnected(self.client):
            self.p.disconnect(self.client)
        self.client = None

    def __enter__(self) -> SimScene:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _tz(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def _planar_pose(xy: np.ndarray, yaw: float, z: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [xy[0], xy[1], z]
    return T


def _hsv_rgba(h: float, s: float, v: float) -> tuple:
    import colorsys

    return (*colorsys.hsv_to_rgb(h, s, v), 1.0)


__all__ = ["OBJECT_KINDS", "AddedObject", "SceneConfig", "SimCamera", "SimScene", "default_object_size",
           "object_parts"]
