"""Closed-loop evaluation in the simulator: the paper's Table III protocol (sec. V-C) and a dynamic variant.

``table3``: 40 scenes, 10 each with 1, 2, 3 and 4 identical mugs plus clutter, scene seeds from the
evaluation stream (``sampling.PURPOSE_EVAL``, disjoint from every training seed), 10 start poses per scene
from the data generator's start-pose sampler: 400 trajectories. Each runs the full runtime path (camera
frames through ``Policy.step``, the ur_rtde-style simulator, ``LoopRunner``) for at most 15 s of simulated
time at 50 Hz, then the inner grasp and a 10 cm lift. Success (``lyrn_runtime.sim.judge``): the reach
converged, the grasp sequence completed and, over the judge's hold window, the followed mug's bottom at least
5 cm above the table, both fingers touching it and its axis within 20 deg of the vertical; each
trajectory's ``judge`` holds the details and the failures.

``dynamic``: 40 trajectories (10 per mug count) in which the followed mug is moved 10-20 cm to a free place
at a random time mid-reach; reports success and the frames the policy took to re-target. The targets are
planned with the protocol (``move_plans``): for every mug of every scene, spots drawn from the scene's own
seed, inside the workspace and clear of the other mugs and the distractors; a scene in which some mug has
fewer than ``move_spots_min`` spots is replaced by the next seed of the protocol's stream (recorded in
``Trajectory.redrawn_from``), so every trajectory has somewhere to move its followed mug, whichever it is.
At the move the first planned spot that is still clear and does not touch the arm is used; each
trajectory's ``move`` records where it went, or why it did not happen.

Shifted protocols (``--shift NAME``, ``lyrn_train.shifts``): table3 or dynamic (reported), dev or
dev-dynamic (for choosing) with the scenes drawn away from the training distribution (look-alikes, light,
colours, camera error, occlusion, mug placement, no mug), each pair on a scene stream of its own
(``sampling.PURPOSE_SHIFTS``); ``ProtocolConfig.shift`` names the shift, and the ``Evaluator`` builds its
scenes and wraps its episodes by it.

``dev``: table3's 40-scene shape with 2 starts per scene (80 trajectories) on scenes of their own
(``sampling.PURPOSE_DEV``): where deployment settings such as ``--control`` are chosen, so that the table3
figures stay a held-out measurement. ``dev-dynamic`` is the same for the dynamic protocol: its 40
trajectories with a moved mug on scenes of their own (``sampling.PURPOSE_DEV_DYNAMIC``).

Along each trajectory the followed instance is the mug whose projected box owns most of the chosen
cluster's cells (the same IoC geometry as the labels); the MAE/MRE of the chosen cluster's (V, u) are taken
against the ground-truth cLf of that instance at the current q. ``--oracle`` runs the ground-truth cLf
controller through the same path (its errors are zero by construction and not reported).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from lyrn_runtime.objects import MUG
from lyrn_runtime.sim.distractors import distractor_boxes, mug_footprint
from lyrn_train.sampling import (
    PURPOSE_DEV,
    PURPOSE_DEV_DYNAMIC,
    PURPOSE_DYNAMIC,
    PURPOSE_EVAL,
    PURPOSE_SHIFTS,
    scene_seed,
)


@dataclass(frozen=True)
class ProtocolConfig:
    name: str = "table3"  # table3 | dynamic | dev | dev-dynamic
    mug_counts: tuple = (1, 2, 3, 4)
    scenes_per_count: int = 10
    starts_per_scene: int = 10
    max_time: float = 15.0  # s of simulated time for the reach
    seed: int = 2026  # base seed of the evaluation stream
    move_distance: tuple = (0.10, 0.20)  # m (dynamic)
    move_time: tuple = (0.4, 1.6)  # s after the start (dynamic): mid-reach (the oracle converges in ~3.5 s)
    move_clearance: float = 0.01  # m between the moved mug's footprint and the other mugs' and distractors'
    move_spots: int = 8  # planned target spots kept per mug (dynamic), tried in order at the move
    move_spots_min: int = 3  # a scene with a mug of fewer spots is redrawn (the arm may cover some of them)
    move_draws: int = 400  # random (direction, distance) draws per mug when planning
    shift: str | None = None  # a shift of lyrn_train.shifts (sampling.PURPOSE_SHIFTS: the shapes it takes)

    def __post_init__(self):
        if self.name not in _PURPOSES:
            raise ValueError(f"protocol must be one of {sorted(_PURPOSES)}, got {self.name!r}")
        if self.shift is not None:
            if self.shift not in PURPOSE_SHIFTS:
                raise ValueError(f"shift must be one of {sorted(PURPOSE_SHIFTS)}, got {self.shift!r}")
            if self.name not in PURPOSE_SHIFTS[self.shift]:
                raise ValueError(f"the {self.shift!r} shift does not apply to protocol {self.name!r} "
                                 f"(it applies to {', '.join(PURPOSE_SHIFTS[self.shift])}; the dynamic "
                                 "shapes move a mug, so not 'empty')")
        if not all(0 <= n <= 4 for n in self.mug_counts):
            raise ValueError(f"mug counts must lie in 1..4 (0 for the empty shift), got {self.mug_counts}")
        if (self.shift == "empty") != (set(self.mug_counts) == {0}):
            raise ValueError(f"mug count 0 goes with the empty shift and only with it, got counts "
                             f"{self.mug_counts} with shift {self.shift!r}")
        if self.scenes_per_count < 1 or self.starts_per_scene < 1 or self.max_time <= 0:
            raise ValueError("scenes_per_count, starts_per_scene and max_time must be positive")
        lo, hi = self.move_distance
        if not (0.0 < lo <= hi <= 0.5):
            raise ValueError(f"move_distance must be (low, high) m, 0 < low <= high <= 0.5, got {(lo, hi)}")
        if not (0.0 <= self.move_clearance <= 0.1):
            raise ValueError(f"move_clearance must be in [0, 0.1] m, got {self.move_clearance}")
        if not (1 <= self.move_spots_min <= self.move_spots <= self.move_draws):
            raise ValueError(
                "need 1 <= move_spots_min <= move_spots <= move_draws, got "
                f"{self.move_spots_min}, {self.move_spots}, {self.move_draws}"
            )

    @property
    def moves_mug(self) -> bool:
        """Whether the followed mug is moved mid-reach (the dynamic protocols)."""
        return self.name in ("dynamic", "dev-dynamic")

    @property
    def purpose(self) -> int | None:
        """The scene-seed stream (``sampling`` purpose): the protocol's, or its shift's under this shape."""
        if self.shift is None:
            return _PURPOSES[self.name]
        return PURPOSE_SHIFTS[self.shift][self.name]


#: each protocol's scene-seed stream (disjoint from each other and from every training stream)
_PURPOSES = {"table3": PURPOSE_EVAL, "dynamic": PURPOSE_DYNAMIC, "dev": PURPOSE_DEV,
             "dev-dynamic": PURPOSE_DEV_DYNAMIC}


PROTOCOLS = {
    "table3": ProtocolConfig(),
    "dynamic": ProtocolConfig(name="dynamic", starts_per_scene=1),
    # table3's shape (40 scenes, 10 per mug count) on scenes of their own, 2 starts each: for choosing
    # deployment settings (``--control``) without looking at the scenes that are reported
    "dev": ProtocolConfig(name="dev", starts_per_scene=2),
    # dynamic's shape on scenes of their own: for choosing models and settings for the dynamic protocol
    "dev-dynamic": ProtocolConfig(name="dev-dynamic", starts_per_scene=1),
}


@dataclass(frozen=True)
class Trajectory:
    index: int
    scene: int  # scene index within the protocol
    n_mugs: int
    scene_seed: int
    start: int  # start-pose index within the scene
    move_spots: tuple = ()  # dynamic: per mug, the planned target spots ((x, y) m, base frame) in order
    redrawn_from: tuple = ()  # dynamic: the stream's seeds this scene replaced (too few spots for a mug)


def trajectories(cfg: ProtocolConfig) -> list[Trajectory]:
    """The protocol's trajectories in a fixed order (scene-major; mug counts interleaved so that
    ``--limit N`` covers every count); the dynamic protocols' carry their move plan (``move_plans``)."""
    purpose = cfg.purpose
    plans = move_plans(cfg) if cfg.moves_mug else None
    out = []
    scene = 0
    for _ in range(cfg.scenes_per_count):
        for n in cfg.mug_counts:
            seed, spots, redrawn = plans[scene] if plans else (scene_seed(cfg.seed, scene, purpose), (), ())
            out.extend(Trajectory(0, scene, n, seed, s, spots, redrawn) for s in range(cfg.starts_per_scene))
            scene += 1
    # interleave starts across scenes so that a prefix is a balanced sample
    order = sorted(range(len(out)), key=lambda i: (out[i].start, out[i].scene))
    return [replace(out[i], index=k) for k, i in enumerate(order)]


_MOVE_TAG = 17  # the move plan's random stream of a scene: default_rng([scene seed, _MOVE_TAG, mug])
MAX_REDRAWS = 100  # seeds tried for one scene before the plan gives up (a config with no room to move)


@lru_cache(maxsize=8)
def move_plans(cfg: ProtocolConfig) -> tuple:
    """Per scene of a dynamic protocol, ``(scene seed, spots per mug, seeds redrawn)``: every mug gets up to
    ``move_spots`` target spots (``plan_spots``); a scene in which a mug has fewer than ``move_spots_min``
    is replaced by the next unused seed of the protocol's stream (indices from the scene count on). With
    the defaults 9 of the 40 ``dynamic`` scenes are redrawn, 7 of the ten 4-mug ones and 2 of the 3-mug
    ones (24 seeds skipped): so its crowded scenes are those with room to move any mug. Deterministic;
    builds one simulator (about 3 s), shifted by ``cfg.shift`` (its look-alikes are obstacles)."""
    purpose, n_scenes = cfg.purpose, cfg.scenes_per_count * len(cfg.mug_counts)
    spare, plans = n_scenes, []
    with scene_factory_for(cfg)() as sim:
        for scene in range(n_scenes):
            n = cfg.mug_counts[scene % len(cfg.mug_counts)]
            seed, redrawn = scene_seed(cfg.seed, scene, purpose), []
            spots = plan_spots(sim, seed, n, cfg)
            while min(len(s) for s in spots) < cfg.move_spots_min:
                if len(redrawn) >= MAX_REDRAWS:
                    raise RuntimeError(f"no scene with room to move each of {n} mugs in {MAX_REDRAWS} seeds")
                redrawn.append(seed)
                seed, spare = scene_seed(cfg.seed, spare, purpose), spare + 1
                spots = plan_spots(sim, seed, n, cfg)
            plans.append((seed, spots, tuple(redrawn)))
    return tuple(plans)


def plan_spots(scene, seed: int, n_mugs: int, cfg: ProtocolConfig) -> tuple:
    """For each mug of the scene ``seed`` (reset here), up to ``cfg.move_spots`` target spots ``(x, y)`` m:
    ``move_distance`` away in a random direction (``cfg.move_draws`` draws from the scene's own seed), each
    ``spot_clear`` with the scene as sampled."""
    scene.reset(seed, n_mugs=n_mugs)
    out = []
    for i, T0 in enumerate(scene.mug_poses()):
        rng, spots = np.random.default_rng([seed, _MOVE_TAG, i]), []
        for _ in range(cfg.move_draws):
            a, d = rng.uniform(-np.pi, np.pi), rng.uniform(*cfg.move_distance)
            T = T0.copy()
            T[:2, 3] += d * np.array([np.cos(a), np.sin(a)])
            if spot_clear(scene, i, T, cfg.move_clearance):
                spots.append((float(T[0, 3]), float(T[1, 3])))
                if len(spots) == cfg.move_spots:
                    break
        out.append(tuple(spots))
    return tuple(out)


def scene_factory_for(cfg: ProtocolConfig) -> Callable[[], object]:
    """The simulator the protocol's trajectories run in: ``SimScene`` or the shift's scene."""
    from lyrn_runtime.sim.scene import SimScene

    if cfg.shift is None:
        return SimScene
    from lyrn_train.shifts import get_shift  # lyrn_train.shifts builds on this module

    return get_shift(cfg.shift).scene_factory


def spot_clear(scene, i: int, T_base_mug: np.ndarray, clearance: float) -> bool:
    """Whether mug ``i`` at ``T_base_mug`` stands inside the workspace with its footprint (``mug_footprint``)
    ``clearance`` m from the other mugs' footprints (where they stand now) and from the distractors' xy
    bounds. The arm is not checked here. These footprints rather than ``free_spot``'s disc of radius body +
    handle about every mug: with that disc some mug has no spot in 18 of the 40 dynamic scenes (every 4-mug
    one)."""
    cfg = scene.config
    x, y = T_base_mug[0, 3], T_base_mug[1, 3]
    if not (cfg.workspace_x[0] <= x <= cfg.workspace_x[1] and cfg.workspace_y[0] <= y <= cfg.workspace_y[1]):
        return False
    mine = mug_footprint(T_base_mug)
    others = [d for k, P in enumerate(scene.mug_poses()) if k != i for d in mug_footprint(P)]
    if any(np.linalg.norm(a - b) < ra + rb + clearance for a, ra in mine for b, rb in others):
        return False
    for lo, hi in distractor_boxes(scene):
        for a, ra in mine:
            if np.linalg.norm(np.maximum(np.maximum(lo - a, a - hi), 0.0)) < ra + clearance:
                return False
    return True


def planned_move(scene, i: int, spots, clearance: float) -> tuple[int, np.ndarray] | None:
    """Move mug ``i`` to the first of its planned ``spots`` that is still ``spot_clear`` and where the mug
    does not touch the arm or the gripper; returns ``(spot index, T_base_mug)``, or None (mug left in
    place: the arm covers every spot now)."""
    T0 = scene.mug_poses()[i]
    for j, (x, y) in enumerate(spots):
        T = T0.copy()
        T[0, 3], T[1, 3] = x, y
        if not spot_clear(scene, i, T, clearance):
            continue
        scene.move_mug(i, T)
        if f"mug{i}" in scene.collisions():
            scene.move_mug(i, T0)
            continue
        return j, T
    return None


def free_spot(scene, i: int, rng: np.random.Generator, dist: tuple) -> np.ndarray | None:
    """A new pose for mug i, 10-20 cm away, inside the workspace, clear of the other mugs and of the
    distractors (a mug teleported into a distractor is thrown off the table by the contact solver), and
    not touching the arm. Moves the mug there; returns the pose, or None (mug left in place)."""
    cfg = scene.config
    poses = scene.mug_poses()
    T0 = poses[i]
    r_mug = MUG.outer_radius + MUG.handle_reach  # m, footprint radius including the handle
    clutter = scene.clutter_footprints()
    for _ in range(200):
        a, d = rng.uniform(-np.pi, np.pi), rng.uniform(*dist)
        x, y = T0[0, 3] + d * np.cos(a), T0[1, 3] + d * np.sin(a)
        if not (
            cfg.workspace_x[0] <= x <= cfg.workspace_x[1] and cfg.workspace_y[0] <= y <= cfg.workspace_y[1]
        ):
            continue
        others = (P for k, P in enumerate(poses) if k != i)
        if any(np.hypot(x - P[0, 3], y - P[1, 3]) < 2.0 * r_mug + 0.01 for P in others):
            continue
        if any(np.hypot(x - c[0], y - c[1]) < r_mug + rc + 0.01 for c, rc in clutter):
            continue
        T = T0.copy()
        T[0, 3], T[1, 3] = x, y
        scene.move_mug(i, T)
        if f"mug{i}" in scene.collisions():  # under the arm or the gripper: try elsewhere
            scene.move_mug(i, T0)
            continue
        return T
    return None
