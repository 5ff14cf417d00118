"""Where a reset puts the scene's bodies: the distractor pool (``CLUTTER``), mug and distractor poses drawn
clear of the footprints placed before them, and the parking spots of the unused bodies.

``ScenePlacement`` is a part of ``SimScene`` (``lyrn_runtime.sim.scene``): it reads the scene's ``p``,
``client``, ``config`` and ``calib``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyrn_runtime.objects import MUG
from lyrn_runtime.sim.util import pose_to_pq

PARK_X = 30.0  # m, where unused bodies wait (far outside the view)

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


class ScenePlacement:
    """Pose sampling and teleporting of the scene's bodies (a part of ``SimScene``)."""

    def _park_pose(self, k: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = [PARK_X + 0.3 * (k % 8), 0.3 * (k // 8), self.calib.table_height + 0.001]
        return T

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

    def _sleep_parked(self) -> None:
        """Put the parked bodies to sleep and keep the scene's own awake. Parked bodies rest on the park
        platform far from the table; awake, the solver still integrates them and their contacts every step
        (a Table III scene's step: 400-650 us with the pool awake, 240-350 us with it asleep, measured). The
        scene's bodies move as before up to rounding: Bullet solved the pool in the same batch, so contacts
        round differently (positions differ from the 8th digit; Table III 400 paired with the pool awake:
        5 gained, 6 lost, p = 1). Active bodies never fall asleep (PyBullet's default), since a mug at rest
        must still react to the fingers."""
        pb_, c = self.p, self.client
        active = set(self.active_mugs) | {cl.body for cl in self.active_clutter}
        for body in self.mug_pool + [cl.body for cl in self.clutter_pool]:
            if body in active:
                pb_.changeDynamics(body, -1, activationState=pb_.ACTIVATION_STATE_DISABLE_SLEEPING,
                                   physicsClientId=c)
                pb_.changeDynamics(body, -1, activationState=pb_.ACTIVATION_STATE_WAKE_UP, physicsClientId=c)
            else:
                pb_.changeDynamics(body, -1, activationState=pb_.ACTIVATION_STATE_ENABLE_SLEEPING,
                                   physicsClientId=c)
                pb_.changeDynamics(body, -1, activationState=pb_.ACTIVATION_STATE_SLEEP, physicsClientId=c)

    def _place(self, body: int, T_com: np.ndarray) -> None:
        pos, quat = pose_to_pq(T_com)
        self.p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=self.client)
        self.p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)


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
