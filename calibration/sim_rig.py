"""The simulated calibration rig: a perturbed 'true' camera and board mount, the board as a textured plate
fixed to the flange of a ``SimScene`` (then lying on the table), and the simulated capture that plans,
checks, drives ``moveJ`` and renders each view. ``lyrn_runtime.sim`` is imported only when a scene or
its physics control is made."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibration.board import BoardConfig, corners_3d, outline_3d, render_board
from calibration.capture_dir import CaptureWriter
from calibration.io import Calibration
from calibration.planning import PlanConfig, path_clear, plan_views, table_board_poses
from calibration.views import FLANGE, TABLE
from lyrn_runtime.kinematics import Q_HOME, forward_kinematics
from lyrn_runtime.se3 import rotvec_to_matrix

#: Arm posture for the table views: panned to the side and folded, out of the over-the-shoulder
#: camera's view of the table workspace (checked in the simulator with ray tests).
Q_PARK = np.array([2.62, -2.37, 2.6, -1.5, -np.pi / 2, 0.0])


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

    def collision_free(q: np.ndarray) -> bool:
        scene.set_q(q)
        rig.follow_flange()
        return not scene.in_collision()

    def accept(q: np.ndarray) -> bool:
        return collision_free(q) and rig.visible(T_cam)

    if qs is None:
        qs = plan_views(
            nominal, board, T_flange_board_guess, PlanConfig(n_views=n_views, seed=seed), accept=accept,
            path_ok=collision_free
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
            q_here = scene.get_q()
            if not path_clear(q_here, q_park, T_flange_board_true, board, truth.table_height + 0.05,
                              path_ok=collision_free):
                for q_via in (Q_HOME, q_park):  # park by way of home when the straight move is not clear
                    if control.moveJ([float(v) for v in q_via], 1.0, 1.4) is False:
                        raise RuntimeError("moveJ to the park posture by way of home failed (simulator)")
            elif control.moveJ([float(v) for v in q_park], 1.0, 1.4) is False:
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
