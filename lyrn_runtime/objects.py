"""Target objects: the mug's geometry (shared by the simulator, the labels and the runtime) and its
goal frame convention."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MugGeometry:
    """A cylindrical mug with a cavity, in its own frame: origin at the centre of the bottom face,
    z up along the symmetry axis, the handle (if any) along +x. Metres."""

    inner_radius: float = 0.040
    wall: float = 0.006
    height: float = 0.100  # bottom face to rim
    bottom: float = 0.008  # thickness of the floor
    handle_reach: float = 0.030  # how far the handle sticks out beyond the outer wall (+x)
    handle_width: float = 0.012
    handle_z: tuple = (0.025, 0.080)  # handle extent along z
    grasp_depth: float = 0.050  # goal origin below the rim (tcp = fingertips); deep enough that a reach
    # stopping 2 cm short (V ~ 1e-4, the network's converged threshold) still has the fingers in the cavity
    mass: float = 0.30  # kg

    def __post_init__(self):
        if not (0.0 < self.grasp_depth < self.height - self.bottom):
            raise ValueError(
                f"grasp_depth must be in (0, {self.height - self.bottom}), got {self.grasp_depth}"
            )
        if self.inner_radius <= 0 or self.wall <= 0:
            raise ValueError("inner_radius and wall must be positive")

    @property
    def outer_radius(self) -> float:
        return self.inner_radius + self.wall

    def bbox_corners(self) -> np.ndarray:
        """The 8 corners (8, 3) of the mug's 3D bounding box in the mug frame (handle included)."""
        r = self.outer_radius
        xs = (-r, r + self.handle_reach)
        return np.array([[x, y, z] for x in xs for y in (-r, r) for z in (0.0, self.height)])


MUG = MugGeometry()

#: Rotation of the goal frame in the mug frame: z points down into the cavity (x kept, y flipped).
R_MUG_GOAL = np.diag([1.0, -1.0, -1.0])


def mug_goal(T_base_mug: np.ndarray, mug: MugGeometry = MUG) -> np.ndarray:
    """``T_base_goal``: origin on the mug axis ``grasp_depth`` below the rim, z pointing down into the
    cavity, so that the tcp's approach axis aligns with it. The mug's continuous symmetry is about
    this z axis."""
    T_mug_goal = np.eye(4)
    T_mug_goal[:3, :3] = R_MUG_GOAL
    T_mug_goal[2, 3] = mug.height - mug.grasp_depth
    return np.asarray(T_base_mug, float) @ T_mug_goal
