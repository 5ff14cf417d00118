"""Capture of calibration views: planned joint configurations, driving the arm with ``moveJ``, saving
each view (image + JSON with the joint angles), and the simulator path (the board as a textured plate
fixed to the flange, then lying on the table).

A capture folder holds ``capture.json`` (board config, image size, crop, the measured board-offset
guess, the source and, in the simulator, the truth) and per view ``view_NNN.png`` + ``view_NNN.json``
(``kind`` = ``flange`` or ``table``, ``q`` in rad). ``load_capture_dir`` + ``detect_views`` re-solve
it offline (``lyrn calibrate --from-dir DIR``).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calibration.board import BoardConfig, BoardDetector, corners_3d, outline_3d, render_board
from calibration.io import Calibration
from calibration.solve import FLANGE, TABLE, T_base_table_board, View
from lyrn_runtime.atomic import atomic_write_text
from lyrn_runtime.kinematics import Q_HOME, forward_kinematics, inverse_kinematics, joint_frames
from lyrn_runtime.se3 import rotvec_to_matrix

#: Arm posture for the table views: panned to the side and folded, out of the over-the-shoulder
#: camera's view of the table workspace (checked in the simulator with ray tests).
Q_PARK = np.array([2.62, -2.37, 2.6, -1.5, -np.pi / 2, 0.0])


def default_T_flange_board(
    board: BoardConfig, side_offset: float = 0.045, standoff: float = 0.01
) -> np.ndarray:
    """The nominal bracket: the plate stands beside the gripper in the plane ``y_f = side_offset``
    (parallel to the flange axis), its long side along flange z starting ``standoff`` beyond the
    flange face, printed face towards flange +y (so the plate hides the gripper from the camera).

    Board axes in the flange frame: x_b = z_f, y_b = -x_f, z_b = -y_f (printed-face normal = +y_f).
    """
    w, _h = board.size
    R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # columns: x_b, y_b, z_b
    centre_f = np.array([0.0, side_offset, standoff + board.margin + w / 2.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, centre_f - R @ board.center
    return T


@dataclass(frozen=True)
class PlanConfig:
    n_views: int = 20
    depth: tuple = (0.55, 0.95)  # m, board centre distance from the camera along its ray
    tilt_deg: tuple = (15.0, 40.0)  # angle between the board normal and the direction to the camera
    image_margin_px: float = 20.0  # the whole plate must project this far inside the image
    min_flange_z: float = 0.12  # m above the table top for the flange
    min_board_z: float = 0.06  # m above the table top for the lowest plate corner
    seed: int = 0
    max_tries: int = 4000

    def __post_init__(self):
        if self.n_views < 3:
            raise ValueError(f"n_views must be >= 3, got {self.n_views}")
        if not (0.1 <= self.depth[0] < self.depth[1] <= 3.0):
            raise ValueError(f"depth must be (near, far) with 0.1 <= near < far <= 3 m, got {self.depth}")
        if not (0.0 <= self.tilt_deg[0] < self.tilt_deg[1] < 80.0):
            raise ValueError(f"tilt_deg must be (lo, hi) within [0, 80) deg, got {self.tilt_deg}")


def _look_rotation(n_out: np.ndarray, roll: float) -> np.ndarray:
    """Rotation of a board whose printed face normal (-z_b) is ``n_out``, rolled by ``roll`` about it."""
    z = -n_out / np.linalg.norm(n_out)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R0 = np.stack([x, y, z], axis=1)
    return R0 @ rotvec_to_matrix(np.array([0.0, 0.0, roll]))


def _arm_hides_board(q: np.ndarray, T_base_board: np.ndarray, calib: Calibration, board: BoardConfig) -> bool:
    """Rough check: does a point of the forearm or wrist lie between the camera and the plate?"""
    frames = joint_frames(q)
    pts = []
    for a, b in zip(frames[2:6], frames[3:7], strict=True):
        for s in np.linspace(0.0, 1.0, 6):
            pts.append((1 - s) * a[:3, 3] + s * b[:3, 3])
    pts = np.array(pts)
    T_cb = calib.T_cam_base
    quad = calib.project(outline_3d(board) @ T_base_board[:3, :3].T + T_base_board[:3, 3])
    centre_c = T_cb[:3, :3] @ (T_base_board[:3, :3] @ board.center + T_base_board[:3, 3]) + T_cb[:3, 3]
    pc = pts @ T_cb[:3, :3].T + T_cb[:3, 3]
    uv = calib.project(pts)
    grow = 60.0  # px, link radius at working distance
    c = quad.mean(axis=0)
    quad_big = (c + (quad - c) * (1.0 + grow / np.linalg.norm(quad - c, axis=1, keepdims=True))).astype(
        np.float32
    )
    for p, z in zip(uv, pc[:, 2], strict=True):
        if z < centre_c[2] and cv2.pointPolygonTest(quad_big, (float(p[0]), float(p[1])), False) >= 0:
            return True
    return False


def plan_views(
    calib: Calibration,
    board: BoardConfig,
    T_flange_board: np.ndarray,
    cfg: PlanConfig | None = None,
    accept: Callable[[np.ndarray], bool] | None = None,
) -> list[np.ndarray]:
    """Joint configurations showing the whole board to the (nominal) camera ``calib``: board centres
    stratified over the image and over depth, tilted towards the camera by ``tilt_deg`` about varied
    axes, reachable elbow-up, plate above the table, arm not in front of the board. ``accept(q)``
    adds a check (e.g. the simulator's collision and occlusion tests). Ordered for short moves."""
    cfg = cfg or PlanConfig()
    rng = np.random.default_rng(cfg.seed)
    W, H = calib.image_size
    Kinv = np.linalg.inv(calib.K)
    R_bc, t_bc = calib.T_base_cam[:3, :3], calib.T_base_cam[:3, 3]
    nx, ny = 4, 3
    cells = [(i, j) for j in range(ny) for i in range(nx)]
    out: list[np.ndarray] = []
    q_prev = Q_HOME.copy()
    tries = 0
    while len(out) < cfg.n_views:
        tries += 1
        if tries > cfg.max_tries:
            raise RuntimeError(
                f"planned only {len(out)} of {cfg.n_views} views in {cfg.max_tries} tries; "
                "widen depth/tilt ranges or check the nominal camera"
            )
        ci, cj = (
            cells[len(out) % len(cells)] if tries < cfg.max_tries // 2 else cells[rng.integers(len(cells))]
        )
        u = (0.1 + 0.8 * (ci + rng.uniform()) / nx) * W
        v = (0.1 + 0.8 * (cj + rng.uniform()) / ny) * H
        ray_c = Kinv @ np.array([u, v, 1.0])
        depth = rng.uniform(*cfg.depth)
        centre = R_bc @ (ray_c / np.linalg.norm(ray_c) * depth) + t_bc
        to_cam = (t_bc - centre) / np.linalg.norm(t_bc - centre)
        tilt = np.radians(rng.uniform(*cfg.tilt_deg))
        axis = np.cross(to_cam, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        n_out = rotvec_to_matrix(axis * tilt) @ to_cam
        R = _look_rotation(n_out, rng.uniform(-np.pi, np.pi))
        T_base_board = np.eye(4)
        T_base_board[:3, :3], T_base_board[:3, 3] = R, centre - R @ board.center
        T_base_flange = T_base_board @ np.linalg.inv(T_flange_board)
        if T_base_flange[2, 3] < cfg.min_flange_z + calib.table_height:
            continue
        corners_b = outline_3d(board) @ R.T + T_base_board[:3, 3]
        if corners_b[:, 2].min() < cfg.min_board_z + calib.table_height:
            continue
        uv = calib.project(corners_b)
        m = cfg.image_margin_px
        if uv[:, 0].min() < m or uv[:, 1].min() < m or uv[:, 0].max() > W - m or uv[:, 1].max() > H - m:
            continue
        ik = inverse_kinematics(T_base_flange, q_seed=q_prev, rng=rng)
        if not ik.success:
            continue
        q = ik.q
        if np.abs(q - q_prev).max() > 2.5 or _arm_hides_board(q, T_base_board, calib, board):
            continue
        if accept is not None and not accept(q):
            continue
        out.append(q)
        q_prev = q
    return out


def table_board_poses(board: BoardConfig, table_height: float, n: int = 4, seed: int = 0) -> list[np.ndarray]:
    """Poses of the board lying on the table around the mug workspace (x in [-0.16, 0.16],
    y in [-0.62, -0.38] m), printed face up, yaw varied."""
    rng = np.random.default_rng(seed)
    spots = [(-0.1, -0.45), (0.1, -0.55), (0.1, -0.42), (-0.1, -0.58), (0.0, -0.5), (0.0, -0.4)]
    out = []
    for i in range(n):
        x, y = spots[i % len(spots)]
        yaw = rng.uniform(-0.6, 0.6) + (np.pi if i % 2 else 0.0)
        T = T_base_table_board(0.0, 0.0, yaw, table_height + board.thickness)
        T[:3, 3] -= T[:3, :3] @ board.center - np.array([x, y, 0.0])  # centre at (x, y)
        out.append(T)
    return out


# --- capture folder ----------------------------------------------------------------------------------
@dataclass
class CaptureMeta:
    board: BoardConfig
    image_size: tuple
    crop: tuple | None = None
    T_flange_board_guess: list | None = None
    source: str = ""
    truth: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "board": self.board.to_dict(),
            "image_size": list(self.image_size),
            "crop": list(self.crop) if self.crop else None,
            "T_flange_board_guess": self.T_flange_board_guess,
            "source": self.source,
            "truth": self.truth,
        }

    @classmethod
    def from_dict(cls, d: dict) -> CaptureMeta:
        return cls(
            BoardConfig.from_dict(d["board"]),
            tuple(d["image_size"]),
            tuple(d["crop"]) if d.get("crop") else None,
            d.get("T_flange_board_guess"),
            d.get("source", ""),
            d.get("truth", {}),
        )


class CaptureWriter:
    """Writes ``capture.json`` and one image + JSON per view into ``folder``."""

    def __init__(self, folder: str | Path, meta: CaptureMeta):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.meta = meta
        self.n = 0
        atomic_write_text(self.folder / "capture.json", json.dumps(meta.to_dict(), indent=2) + "\n")

    def add(self, image: np.ndarray, kind: str, q: np.ndarray | None, extra: dict | None = None) -> str:
        name = f"view_{self.n:03d}"
        self.n += 1
        if not cv2.imwrite(str(self.folder / f"{name}.png"), image):
            raise OSError(f"cannot write {self.folder / name}.png")
        rec = {
            "kind": kind,
            "image": f"{name}.png",
            "q": None if q is None else [float(v) for v in q],
            **(extra or {}),
        }
        atomic_write_text(self.folder / f"{name}.json", json.dumps(rec, indent=2) + "\n")
        return name


def load_capture_dir(folder: str | Path) -> tuple[CaptureMeta, list[dict]]:
    """``capture.json`` and the per-view records (each with ``name`` and ``path`` added), sorted."""
    folder = Path(folder)
    meta_path = folder / "capture.json"
    if not meta_path.exists():
        raise FileNotFoundError(f"{meta_path} not found: not a capture folder")
    meta = CaptureMeta.from_dict(json.loads(meta_path.read_text()))
    recs = []
    for p in sorted(folder.glob("view_*.json")):
        r = json.loads(p.read_text())
        if r.get("kind") not in (FLANGE, TABLE):
            raise ValueError(f"{p}: 'kind' must be '{FLANGE}' or '{TABLE}', got {r.get('kind')!r}")
        if r["kind"] == FLANGE and (not isinstance(r.get("q"), list) or len(r["q"]) != 6):
            raise ValueError(f"{p}: a flange view needs 'q' with 6 joint angles (rad)")
        recs.append({**r, "name": p.stem, "path": str(folder / r.get("image", p.stem + ".png"))})
    return meta, recs


def detect_views(meta: CaptureMeta, records: Iterable[dict], progress=None) -> list[View]:
    det = BoardDetector(meta.board)
    views = []
    for r in progress(list(records)) if progress else records:
        img = cv2.imread(r["path"], cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"cannot read image {r['path']}")
        views.append(View(r["name"], r["kind"], det.detect(img), r.get("q")))
    return views


# --- driving an arm ----------------------------------------------------------------------------------
def capture_robot(
    control,
    grab: Callable[[], np.ndarray],
    qs: list[np.ndarray],
    writer: CaptureWriter | None = None,
    speed: float = 0.5,
    acceleration: float = 0.8,
    settle: Callable[[], None] | None = None,
    receive=None,
    progress=None,
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Drive ``control.moveJ`` through ``qs`` (rad), grab a frame at each, save it. Returns
    ``[(name, image, q_measured)]``; ``q_measured`` is ``receive.getActualQ()`` when given."""
    out = []
    for i, q in enumerate(progress(qs) if progress else qs):
        ok = control.moveJ([float(v) for v in q], speed, acceleration)
        if ok is False:
            raise RuntimeError(f"moveJ to view {i} failed: {np.round(q, 3).tolist()}")
        if settle:
            settle()
        q_meas = np.asarray(receive.getActualQ(), float) if receive is not None else np.asarray(q, float)
        img = grab()
        name = writer.add(img, FLANGE, q_meas) if writer else f"view_{i:03d}"
        out.append((name, img, q_meas))
    return out


def load_q_list(path: str | Path) -> list[np.ndarray]:
    """A user-given list of joint configurations: JSON list of 6-vectors (rad)."""
    data = json.loads(Path(path).read_text())
    qs = [np.asarray(q, float) for q in data]
    for i, q in enumerate(qs):
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"{path}: entry {i} must be 6 finite joint angles (rad), got {data[i]!r}")
    return qs


def flange_pose(q: np.ndarray) -> np.ndarray:
    return forward_kinematics(np.asarray(q, float))


def perturb_calibration(
    calib: Calibration, seed: int, position: float = 0.03, rotation_deg: float = 3.0
) -> Calibration:
    """A copy of ``calib`` with the camera moved by up to ``position`` m per axis and rotated by up to
    ``rotation_deg`` about a random axis (deterministic in ``seed``): the simulator's 'true' camera."""
    rng = np.random.default_rng(seed)
    T = calib.T_base_cam.copy()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T[:3, :3] = rotvec_to_matrix(axis * np.radians(rng.uniform(0.5, 1.0) * rotation_deg)) @ T[:3, :3]
    T[:3, 3] += rng.uniform(-position, position, 3)
    return Calibration(
        calib.K.copy(),
        calib.dist.copy(),
        calib.image_size,
        T,
        calib.table_height,
        calib.crop,
        {},
        {"source": "perturbed", "seed": seed, "base": calib.provenance.get("source", "")},
    )


def perturb_pose(T: np.ndarray, seed: int, position: float = 0.005, rotation_deg: float = 2.0) -> np.ndarray:
    """``T`` moved by up to ``position`` m per axis and rotated by up to ``rotation_deg`` (seeded)."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    D = np.eye(4)
    D[:3, :3] = rotvec_to_matrix(axis * np.radians(rng.uniform(0.5, 1.0) * rotation_deg))
    D[:3, 3] = rng.uniform(-position, position, 3)
    return T @ D


# --- simulator ---------------------------------------------------------------------------------------
class SimBoard:
    """The board as a textured plate in a ``SimScene`` (pybullet visual shape, no collision shape):
    fixed to the flange link at ``T_flange_board`` (``follow_flange``), or lying on the table (``place``)."""

    def __init__(self, scene, board: BoardConfig, T_flange_board: np.ndarray, px_per_m: float = 4000.0):
        import tempfile

        self.scene, self.board = scene, board
        self.T_flange_board = np.asarray(T_flange_board, float)
        p, c = scene.p, scene.client
        folder = Path(tempfile.mkdtemp(prefix="lyrn_board_"))
        tex_path = folder / "board.png"
        cv2.imwrite(str(tex_path), render_board(board, px_per_m))
        tex = p.loadTexture(str(tex_path), physicsClientId=c)
        o = outline_3d(board)
        w, h = board.size
        m = board.margin
        uv = [[(x + m) / (w + 2 * m), 1.0 - (y + m) / (h + 2 * m)] for x, y, _ in o]  # texture v runs up
        # two faces: the printed one (normal -z_b) and the back (same texture, never looked at)
        vs = p.createVisualShape(
            p.GEOM_MESH,
            vertices=[list(v) for v in o] * 2,
            indices=[0, 1, 2, 0, 2, 3, 4, 6, 5, 4, 7, 6],
            uvs=uv + uv,
            normals=[[0, 0, -1]] * 4 + [[0, 0, 1]] * 4,
            physicsClientId=c,
        )
        if vs < 0:
            raise RuntimeError("pybullet could not create the board's visual shape")
        self.body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, physicsClientId=c)
        p.changeVisualShape(self.body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=c)
        self.T_base_board = np.eye(4)

    def T_base_flange_link(self) -> np.ndarray:
        """The simulator's own flange link pose (pybullet), independent of the DH model."""
        from lyrn_runtime.sim.util import pq_to_pose

        s = self.scene
        st = s.p.getLinkState(
            s.robot_id, s.flange_link, computeForwardKinematics=True, physicsClientId=s.client
        )
        return pq_to_pose(st[4], st[5])

    def follow_flange(self) -> np.ndarray:
        """Put the plate at the flange link's pose times ``T_flange_board``; returns ``T_base_board``."""
        return self.place(self.T_base_flange_link() @ self.T_flange_board)

    def place(self, T_base_board: np.ndarray) -> np.ndarray:
        from lyrn_runtime.sim.util import pose_to_pq

        self.T_base_board = np.asarray(T_base_board, float)
        pos, quat = pose_to_pq(self.T_base_board)
        self.scene.p.resetBasePositionAndOrientation(self.body, pos, quat, physicsClientId=self.scene.client)
        return self.T_base_board

    def visible(self, T_base_cam: np.ndarray) -> bool:
        """No collision shape (arm, gripper, table, objects) between the camera and any plate corner
        or ChArUco corner (pybullet ray tests; the plate itself has no collision shape)."""
        s = self.scene
        pts = np.vstack([outline_3d(self.board), corners_3d(self.board)])
        pts = pts @ self.T_base_board[:3, :3].T + self.T_base_board[:3, 3]
        cam = T_base_cam[:3, 3]
        ends = pts + 0.002 * (cam - pts) / np.linalg.norm(cam - pts, axis=1, keepdims=True)  # just in front
        hits = s.p.rayTestBatch([cam.tolist()] * len(ends), ends.tolist(), physicsClientId=s.client)
        return all(h[0] < 0 for h in hits)


class _KinematicControl:
    """``moveJ`` that teleports the simulated arm (used when ``lyrn_runtime.sim.rtde`` is unavailable)."""

    def __init__(self, scene):
        self.scene = scene

    def moveJ(self, q, speed: float = 1.05, acceleration: float = 1.4, asynchronous: bool = False) -> bool:
        self.scene.set_q(np.asarray(q, float))
        return True


def sim_control(scene, physics: bool = False):
    """The ur_rtde-style control interface used for a simulated capture: with ``physics`` the
    simulator's ``SimRTDEControl`` (moves stepped through PyBullet, seconds per move), otherwise a
    ``moveJ`` that teleports the arm (the calibration only needs the final joint angles)."""
    if physics:
        from lyrn_runtime.sim.rtde import SimRTDEControl

        return SimRTDEControl(scene)
    return _KinematicControl(scene)


@dataclass
class SimCapture:
    """Everything a simulated capture produced, with the truth to score against."""

    images: list  # [(name, kind, image BGR, q or None)]
    truth_calib: Calibration
    T_flange_board_true: np.ndarray  # relative to the DH flange frame
    T_base_cam_render: np.ndarray


def make_sim_scene(truth: Calibration):
    """A plain ``SimScene`` for calibration: no randomisation (camera pose = ``truth``), no clutter, the
    mug moved out of the way."""
    from lyrn_runtime.sim.scene import SceneConfig, SimScene

    scene = SimScene(calib=truth, config=SceneConfig(n_mugs=(1, 1), n_clutter=(0, 0), randomize=False))
    far = np.eye(4)
    far[:3, 3] = (30.0, 5.0, truth.table_height)
    for i in range(len(scene.active_mugs)):
        scene.move_mug(i, far)
    return scene


def capture_sim(
    scene,
    board: BoardConfig,
    T_flange_board_true: np.ndarray,
    nominal: Calibration,
    T_flange_board_guess: np.ndarray,
    n_views: int = 20,
    n_table_views: int = 3,
    seed: int = 0,
    qs: list[np.ndarray] | None = None,
    writer: CaptureWriter | None = None,
    progress=None,
    physics: bool = False,
) -> SimCapture:
    """Plan (with the nominal camera and the guessed board offset, like on the real arm), check each
    plan in the simulator (no collision, board unoccluded for the true camera), drive ``moveJ``, render
    full-resolution frames; then park the arm and render the board lying on the table."""
    truth = scene.camera.calib
    T_cam = scene.camera.T_base_cam if scene.camera.T_base_cam is not None else truth.T_base_cam
    rig = SimBoard(scene, board, T_flange_board_true)
    control = sim_control(scene, physics)

    def accept(q: np.ndarray) -> bool:
        scene.set_q(q)
        rig.follow_flange()
        return not scene.in_collision() and rig.visible(T_cam)

    if qs is None:
        qs = plan_views(
            nominal, board, T_flange_board_guess, PlanConfig(n_views=n_views, seed=seed), accept=accept
        )
    offsets = []
    images = []
    q_park, table_poses = _visible_table_poses(scene, rig, board, T_cam, n_table_views, seed)
    jobs = [(FLANGE, q) for q in qs] + [(TABLE, T) for T in table_poses]
    for kind, item in progress(jobs) if progress else jobs:
        if kind == FLANGE:
            if control.moveJ([float(v) for v in item], 1.0, 1.4) is False:
                raise RuntimeError(f"moveJ to {np.round(item, 3).tolist()} failed in the simulator")
            q = scene.get_q()
            T_bb = rig.follow_flange()
            offsets.append(np.linalg.inv(forward_kinematics(q)) @ T_bb)
        else:
            if control.moveJ([float(v) for v in q_park], 1.0, 1.4) is False:
                raise RuntimeError("moveJ to the park posture failed in the simulator")
            q = None
            rig.place(item)
        img = scene.render(1.0)
        name = writer.add(img, kind, q) if writer else f"view_{len(images):03d}"
        images.append((name, kind, img, q))
    T_fb_true = offsets[0] if offsets else np.asarray(T_flange_board_true, float)
    if offsets and max(np.abs(T - T_fb_true).max() for T in offsets) > 1e-6:
        raise RuntimeError(
            "the simulator's flange link does not follow the DH flange frame (board offset varies)"
        )
    return SimCapture(images, truth, T_fb_true, T_cam)


def _visible_table_poses(scene, rig: SimBoard, board: BoardConfig, T_cam: np.ndarray, n: int, seed: int):
    """A park posture (``Q_PARK`` or a fallback) and ``n`` table board poses that the camera sees whole."""
    if n <= 0:
        return Q_PARK, []
    candidates = [Q_PARK] + [
        np.array([a, -2.37, 2.6, -1.5, -np.pi / 2, 0.0]) for a in (3.14, 2.09, -2.62, 0.0)
    ]
    best: tuple = (Q_PARK, [])
    for q_park in candidates:
        scene.set_q(q_park)
        if scene.in_collision():
            continue
        out = []
        for T in table_board_poses(board, scene.camera.calib.table_height, n=3 * n, seed=seed):
            rig.place(T)
            if rig.visible(T_cam):
                out.append(T)
            if len(out) == n:
                return q_park, out
        if len(out) > len(best[1]):
            best = (q_park, out)
    raise RuntimeError(f"only {len(best[1])} of {n} table board poses are visible with the arm parked")
