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

import numpy as np
import pybullet as pb
import pybullet_data

from lyrn_runtime.calibration_file import Calibration
from lyrn_runtime.calibration_file import load as load_calibration
from lyrn_runtime.kinematics import Q_HOME
from lyrn_runtime.objects import mug_goal
from lyrn_runtime.sim.added_objects import AddedObject, AddedObjects
from lyrn_runtime.sim.assets import _make_noise_textures, _make_textures, _write_once
from lyrn_runtime.sim.backdrop import Backdrop
from lyrn_runtime.sim.camera import SimCamera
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
from lyrn_runtime.sim.mug import MugModel
from lyrn_runtime.sim.placement import CLUTTER, PARK_X, ScenePlacement, _Clutter, _tz
from lyrn_runtime.sim.randomization import SceneRandomization
from lyrn_runtime.sim.scene_config import MAX_MUGS, SceneConfig
from lyrn_runtime.sim.ur5 import ARM_JOINTS, robot_urdf
from lyrn_runtime.sim.util import pose_to_pq, pq_to_pose

_PLACEMENT_TAG = 37  # the stream of mug placements under mug_edge_band / mug_max_gap


class SimScene(ScenePlacement, SceneRandomization, AddedObjects):
    """One PyBullet client holding the lab; ``reset`` re-samples it deterministically from a seed.

    Placement (``placement.py``), the per-reset look (``randomization.py``) and added objects
    (``added_objects.py``) are its parts; construction, reset, state and collisions are here."""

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
        static = (self.table_id, self.floor_id, self.wall_id)  # their looks change only in reset
        self.camera = SimCamera(self.calib, pb, self.client, clock=lambda: self.time,
                                backdrop=Backdrop(pb, self.client, static))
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
        self._sleep_parked()
        self.set_q(Q_HOME)
        self.gripper.reset_closed()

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


__all__ = ["OBJECT_KINDS", "AddedObject", "SceneConfig", "SimCamera", "SimScene", "default_object_size",
           "object_parts"]
