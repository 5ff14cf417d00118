"""Near-miss rollouts: training states with the gripper beside a mug, not over it.

The data generator's rollouts head for a mug's grasp goal, so the gripper is seen either far from a mug or
on the approach axis above it. The closed loop also meets the gripper a few centimetres beside a mug at
grasp height, its fingers in front of the mug in the image: a mug moved next to the gripper (the dynamic
protocol) or a start pose beside one. There the shipped network keeps no cell on the mug of dynamic
trajectory 20, and the IoC towers none on dynamic 20 and 24 and table3 180 and 300 (`docs/experiments.md`,
"Near-miss rollouts").

A near-miss sample rolls out towards the followed mug's goal moved sideways by ``lateral`` m (base-frame
xy, in a uniform direction) and up by ``lift`` m; its labels stay those of the real mugs (IoC boxes, V
and u at the sample's q), so the network sees the gripper beside a mug and is told where that mug is.
Drawn per sample on a stream of its own (``near_miss_rng``), so a config with ``prob`` 0 gives the same
samples as one without the option.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_NEAR_MISS_TAG = 64  # default_rng([scene seed, tag, sample index in the scene, try])


@dataclass(frozen=True)
class NearMissConfig:
    """Share of samples rolled out towards a goal beside the mug, and how far beside (m)."""

    prob: float = 0.0  # per sample; 0 = off
    lateral: tuple = (0.05, 0.12)  # m, base-frame xy offset of the goal from the mug's grasp goal
    lift: tuple = (0.0, 0.08)  # m, the goal raised by this (tcp above the grasp height)

    def __post_init__(self):
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"NearMissConfig.prob must be in [0, 1], got {self.prob}")
        for name in ("lateral", "lift"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 0.5:
                raise ValueError(f"NearMissConfig.{name} must be (low, high) m with 0 <= low <= high <= 0.5, "
                                 f"got {(lo, hi)}")


def near_miss_rng(scene_seed: int, sample: int, attempt: int) -> np.random.Generator:
    """The stream of one sample attempt's near-miss draw."""
    return np.random.default_rng([int(scene_seed), _NEAR_MISS_TAG, int(sample), int(attempt)])


def offset_goal(T_base_goal: np.ndarray, lateral_m: float, angle_rad: float, lift_m: float) -> np.ndarray:
    """``T_base_goal`` (4, 4) translated by ``lateral_m`` along base-frame (cos a, sin a, 0) and ``lift_m``
    along base z; the orientation is unchanged."""
    T = np.array(T_base_goal, dtype=float, copy=True)
    T[:3, 3] += [lateral_m * np.cos(angle_rad), lateral_m * np.sin(angle_rad), lift_m]
    return T


def draw_goal(T_base_goal: np.ndarray, cfg: NearMissConfig, rng: np.random.Generator):
    """(goal (4, 4), offset (3,) m in the base frame, or None): the rollout goal of one sample attempt,
    a near-miss goal with probability ``cfg.prob``, else ``T_base_goal`` itself."""
    if cfg.prob <= 0.0 or rng.random() >= cfg.prob:
        return T_base_goal, None
    d, a, h = rng.uniform(*cfg.lateral), rng.uniform(-np.pi, np.pi), rng.uniform(*cfg.lift)
    T = offset_goal(T_base_goal, d, a, h)
    return T, T[:3, 3] - np.asarray(T_base_goal, float)[:3, 3]
