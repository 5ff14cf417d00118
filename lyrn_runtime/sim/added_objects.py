"""Objects added to a scene that are not mugs (``SimScene.add_object``): dynamic bodies built from the
``object_parts`` shapes of ``lyrn_runtime.sim.distractors``, removed on the next reset.

``AddedObjects`` is a part of ``SimScene``: it reads the scene's ``p``, ``client`` and keeps
``objects`` (handle -> ``AddedObject``) and a cache of compound shapes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyrn_runtime.sim.distractors import default_object_size, object_parts
from lyrn_runtime.sim.mug import MAX_COMPOUND, MUG_FRICTION
from lyrn_runtime.sim.placement import _tz
from lyrn_runtime.sim.util import pose_to_pq, pq_to_pose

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


class AddedObjects:
    """``add_object`` / ``remove_object`` / ``object_pose`` of ``SimScene``."""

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
