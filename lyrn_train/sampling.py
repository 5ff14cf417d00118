"""Sampling shared by data generation and the closed-loop evaluation protocol (paper IV-B).

- Start poses: tcp translation uniform in a box over the workspace; roll/pitch/yaw offsets from the
  tool-down orientation uniform within bounds, kept only if the tool axis points into the workspace;
  IK to joints (elbow up); unreachable or colliding samples are rejected, never clamped.
- Scene seeds: derived from (purpose, base seed, index) so that training and evaluation seeds never
  coincide.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyrn_runtime import kinematics as kin

PURPOSE_TRAIN = 0
PURPOSE_EVAL = 1
PURPOSE_DYNAMIC = 2
PURPOSE_DAGGER = 3  # closed-loop data collection (lyrn_train.dagger): training scenes of their own
PURPOSE_DEV = 4  # the 'dev' closed-loop protocol: scenes for tuning deployment settings, never for reporting
PURPOSE_DEV_DYNAMIC = 5  # 'dev-dynamic': the dynamic protocol on scenes for tuning, never for reporting
PURPOSE_FAULTS = 6  # the fault-injection campaign (lyrn_train.faults)
#: the shift suite (lyrn_train.shifts): each shift's scene stream under each protocol shape it applies to. The
#: reported figures come from table3 and dynamic; dev and dev-dynamic are the streams models and settings are
#: chosen on. ``empty`` has no mug to move, so no dynamic shape.
PURPOSE_SHIFTS = {
    "colour": {"table3": 7, "dynamic": 8, "dev": 22, "dev-dynamic": 23},
    "lookalikes": {"table3": 9, "dynamic": 10, "dev": 24, "dev-dynamic": 25},
    "light": {"table3": 11, "dynamic": 12, "dev": 26, "dev-dynamic": 27},
    "camera-error": {"table3": 13, "dynamic": 14, "dev": 28, "dev-dynamic": 29},
    "occlusion": {"table3": 15, "dynamic": 16, "dev": 30, "dev-dynamic": 31},
    "far": {"table3": 17, "dynamic": 18, "dev": 32, "dev-dynamic": 33},
    "packed": {"table3": 19, "dynamic": 20, "dev": 34, "dev-dynamic": 35},
    "empty": {"table3": 21, "dev": 36},
    "joint-noise": {"table3": 37, "dynamic": 38, "dev": 39, "dev-dynamic": 40},
}

#: tool pointing straight down (tcp z = -base z), tcp x = base x
R_TOOL_DOWN = np.diag([1.0, -1.0, -1.0])


def scene_seed(base_seed: int, index: int, purpose: int = PURPOSE_TRAIN) -> int:
    """A 31-bit scene seed; distinct purposes give disjoint streams (checked by a test)."""
    state = np.random.SeedSequence([int(purpose), int(base_seed), int(index)]).generate_state(2)
    return int((int(state[0]) << 32 | int(state[1])) % (2**31 - 1))


@dataclass(frozen=True)
class StartPoseConfig:
    """Start-pose box (base frame, m) and orientation bounds (rad) of the tcp."""

    x: tuple = (-0.22, 0.22)
    y: tuple = (-0.68, -0.32)
    z: tuple = (0.18, 0.42)  # above the table top
    euler_bound: float = 0.45  # rad, each of roll/pitch/yaw offset uniform in [-b, b] (yaw: full circle)
    full_yaw: bool = True  # yaw about the tool axis uniform in [-pi, pi) (the mug is symmetric about it)
    aim_region_x: tuple = (-0.30, 0.30)  # the tool axis must hit the table inside this region
    aim_region_y: tuple = (-0.80, -0.20)
    max_tries: int = 50

    def __post_init__(self):
        for name in ("x", "y", "z", "aim_region_x", "aim_region_y"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(
                    f"StartPoseConfig.{name} must be (low, high) with low < high, got {(lo, hi)}"
                )
        if not 0 <= self.euler_bound <= np.pi / 2:
            raise ValueError(f"euler_bound must be in [0, pi/2] rad, got {self.euler_bound}")


def _euler_xyz(r, p, y) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


def sample_tcp_pose(
    rng: np.random.Generator, cfg: StartPoseConfig, table_height: float = 0.0
) -> np.ndarray | None:
    """One ``T_base_tcp`` candidate, or None when the tool axis misses the aim region."""
    b = cfg.euler_bound
    yaw = rng.uniform(-np.pi, np.pi) if cfg.full_yaw else rng.uniform(-b, b)
    R = _euler_xyz(rng.uniform(-b, b), rng.uniform(-b, b), 0.0) @ R_TOOL_DOWN @ _euler_xyz(0.0, 0.0, yaw)
    p = np.array([rng.uniform(*cfg.x), rng.uniform(*cfg.y), table_height + rng.uniform(*cfg.z)])
    z = R[:, 2]
    if z[2] > -0.3:  # must point down towards the table
        return None
    t = (table_height - p[2]) / z[2]
    hit = p + t * z
    if not (
        cfg.aim_region_x[0] <= hit[0] <= cfg.aim_region_x[1]
        and cfg.aim_region_y[0] <= hit[1] <= cfg.aim_region_y[1]
    ):
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def sample_start_q(rng: np.random.Generator, cfg: StartPoseConfig, collides=None, table_height: float = 0.0):
    """Joint angles of a reachable, collision-free start pose, or None after ``max_tries``.

    ``collides(q) -> bool`` is the scene's collision check (None: no check).
    """
    ik_cfg = kin.IKConfig(n_random_seeds=3, max_iter=100)
    for _ in range(cfg.max_tries):
        T = sample_tcp_pose(rng, cfg, table_height)
        if T is None:
            continue
        res = kin.inverse_kinematics(T, tcp=kin.T_FLANGE_TCP, rng=rng, cfg=ik_cfg)
        if not res.success:
            continue
        if collides is not None and collides(res.q):
            continue
        return res.q
    return None
