"""A mug with a real cavity for PyBullet, built from ``lyrn_runtime.objects.MUG``.

Collision and visual shape: a compound of a floor disk (cylinder of the outer radius, ``MUG.bottom``
thick), ``n_walls`` (default 24) wall boxes tangent to the inner radius ``MUG.inner_radius`` (0.040 m),
``MUG.wall`` thick and ``MUG.height`` tall, and an optional handle of three boxes along +x. It is
concave, so fingers can enter the cavity. Frame: the mug frame of ``objects.py`` (centre of the bottom
face, z up); the centre of mass lies ``com_height()`` above it on the axis (PyBullet reports the base
pose at the centre of mass, see ``MugModel.T_com_mug``). Shapes are created once per client and shared
by every instance, so all mugs are identical.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyrn_runtime.objects import MUG, MugGeometry
from lyrn_runtime.sim.util import pose_to_pq, pq_to_pose

MUG_FRICTION = 1.0


@dataclass(frozen=True)
class MugShapeConfig:
    n_walls: int = 24
    handle: bool = True

    def __post_init__(self):
        if self.n_walls < 16:
            raise ValueError(f"n_walls must be >= 16 for a round cavity, got {self.n_walls}")


def _yaw_quat(a: float) -> tuple:
    return (0.0, 0.0, float(np.sin(a / 2)), float(np.cos(a / 2)))


def mug_parts(mug: MugGeometry = MUG, cfg: MugShapeConfig = MugShapeConfig()) -> list[tuple]:
    """Boxes/cylinders of the mug in its frame: (kind, dims, position (3,), quaternion (4,))."""
    r_mid = mug.inner_radius + mug.wall / 2
    seg = (
        2.0 * (mug.inner_radius + mug.wall) * np.tan(np.pi / cfg.n_walls)
    )  # outer chord, walls overlap slightly
    parts = [("cyl", (mug.outer_radius, mug.bottom), (0.0, 0.0, mug.bottom / 2), (0, 0, 0, 1))]
    wall_h = mug.height - mug.bottom
    for i in range(cfg.n_walls):
        a = 2 * np.pi * (i + 0.5) / cfg.n_walls
        pos = (r_mid * np.cos(a), r_mid * np.sin(a), mug.bottom + wall_h / 2)
        parts.append(("box", (mug.wall / 2, seg / 2, wall_h / 2), pos, _yaw_quat(a)))
    if cfg.handle:
        w, (z0, z1) = mug.handle_width, mug.handle_z
        ro, reach = mug.outer_radius, mug.handle_reach
        parts.append(
            ("box", (reach / 2 + 0.002, w / 2, w / 2), (ro + reach / 2 - 0.002, 0, z1 - w / 2), (0, 0, 0, 1))
        )
        parts.append(
            ("box", (reach / 2 + 0.002, w / 2, w / 2), (ro + reach / 2 - 0.002, 0, z0 + w / 2), (0, 0, 0, 1))
        )
        parts.append(
            ("box", (w / 2, w / 2, (z1 - z0) / 2), (ro + reach - w / 2, 0, (z0 + z1) / 2), (0, 0, 0, 1))
        )
    return parts


def com_height(mug: MugGeometry = MUG) -> float:
    """Height of the centre of mass above the bottom face (floor and walls by volume), m."""
    floor = np.pi * mug.outer_radius**2 * mug.bottom
    wall_h = mug.height - mug.bottom
    walls = np.pi * (mug.outer_radius**2 - mug.inner_radius**2) * wall_h
    return float((floor * mug.bottom / 2 + walls * (mug.bottom + wall_h / 2)) / (floor + walls))


#: PyBullet holds at most 16 shapes in one compound; the mug is split over a base and fixed links.
MAX_COMPOUND = 16


class MugModel:
    """Collision and visual shapes of the mug in one client, shared by all instances.

    The parts (floor, walls, handle) are split in groups of at most ``MAX_COMPOUND`` shapes: the first
    group is the base, the others are links fixed to it at the same frame."""

    def __init__(self, p, client: int, mug: MugGeometry = MUG, cfg: MugShapeConfig = MugShapeConfig()):
        self.p, self.client, self.mug = p, client, mug
        self.zc = com_height(mug)
        parts = mug_parts(mug, cfg)
        groups = [parts[i : i + MAX_COMPOUND] for i in range(0, len(parts), MAX_COMPOUND)]
        self.shapes = [self._compound(g) for g in groups]  # [(collision, visual)]
        self.masses = [mug.mass * len(g) / len(parts) for g in groups]
        self.T_com_mug = np.eye(4)
        self.T_com_mug[2, 3] = -self.zc

    def _compound(self, parts: list[tuple]) -> tuple[int, int]:
        p = self.p
        kw = dict(
            shapeTypes=[p.GEOM_CYLINDER if k == "cyl" else p.GEOM_BOX for k, *_ in parts],
            radii=[d[0] if k == "cyl" else 0.0 for k, d, *_ in parts],
            lengths=[d[1] if k == "cyl" else 0.0 for k, d, *_ in parts],
            halfExtents=[list(d) if k == "box" else [0.0, 0.0, 0.0] for k, d, *_ in parts],
            physicsClientId=self.client,
        )
        # positions are relative to the centre of mass (the base frame PyBullet uses)
        pos = [[x, y, z - self.zc] for _, _, (x, y, z), _ in parts]
        quat = [list(q) for *_, q in parts]
        col = p.createCollisionShapeArray(collisionFramePositions=pos, collisionFrameOrientations=quat, **kw)
        vis = p.createVisualShapeArray(visualFramePositions=pos, visualFrameOrientations=quat, **kw)
        return col, vis

    def create(self, T_base_mug: np.ndarray, rgba=(0.9, 0.9, 0.9, 1.0)) -> int:
        p, c = self.p, self.client
        pos, quat = self.com_pose(T_base_mug)
        links = self.shapes[1:]
        n = len(links)
        body = p.createMultiBody(
            baseMass=self.masses[0],
            baseCollisionShapeIndex=self.shapes[0][0],
            baseVisualShapeIndex=self.shapes[0][1],
            basePosition=pos,
            baseOrientation=quat,
            linkMasses=self.masses[1:],
            linkCollisionShapeIndices=[s[0] for s in links],
            linkVisualShapeIndices=[s[1] for s in links],
            linkPositions=[[0, 0, 0]] * n,
            linkOrientations=[[0, 0, 0, 1]] * n,
            linkInertialFramePositions=[[0, 0, 0]] * n,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
            linkParentIndices=[0] * n,
            linkJointTypes=[p.JOINT_FIXED] * n,
            linkJointAxis=[[0, 0, 1]] * n,
            physicsClientId=c,
        )
        for link in range(-1, n):
            p.changeDynamics(
                body,
                link,
                lateralFriction=MUG_FRICTION,
                spinningFriction=0.001,
                rollingFriction=0.0,
                physicsClientId=c,
            )
        self.set_color(body, rgba)
        return body

    def set_color(self, body: int, rgba) -> None:
        for link in range(-1, len(self.shapes) - 1):
            self.p.changeVisualShape(body, link, rgbaColor=list(rgba), physicsClientId=self.client)

    def com_pose(self, T_base_mug: np.ndarray) -> tuple[list, list]:
        """PyBullet base (centre of mass) position and quaternion of a mug at ``T_base_mug``."""
        return pose_to_pq(np.asarray(T_base_mug, float) @ np.linalg.inv(self.T_com_mug))

    def T_base_mug(self, pos, quat) -> np.ndarray:
        return pq_to_pose(pos, quat) @ self.T_com_mug
