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

Shifted protocols (``--shift NAME``, ``lyrn_train.shifts``): table3 or dynamic with the scenes drawn away
from the training distribution (look-alikes, light, colours, camera error, occlusion, mug placement, no mug),
each on a scene stream of its own (``sampling.PURPOSE_SHIFTS``); ``ProtocolConfig.shift`` names the shift,
and the ``Evaluator`` builds its scenes and wraps its episodes by it.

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

import json
import multiprocessing as mp
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.atomic import atomic_write_text
from lyrn_runtime.control import ControlConfig
from lyrn_runtime.lyapunov import clf_control
from lyrn_runtime.objects import MUG
from lyrn_runtime.policy import LIFTING, recovery_phase
from lyrn_runtime.preprocess import CropResize
from lyrn_train.labels import ioc_and_owner, mug_box_input
from lyrn_train.presets import get_preset
from lyrn_train.sampling import (
    PURPOSE_DEV,
    PURPOSE_DEV_DYNAMIC,
    PURPOSE_DYNAMIC,
    PURPOSE_EVAL,
    PURPOSE_SHIFTS,
    StartPoseConfig,
    sample_start_q,
    scene_seed,
)
from lyrn_train.stats import wilson_interval

MRE_EPS = 1e-3  # paper IV-C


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
    shift: str | None = None  # a distribution shift of lyrn_train.shifts (table3 and dynamic only)

    def __post_init__(self):
        if self.name not in _PURPOSES:
            raise ValueError(f"protocol must be one of {sorted(_PURPOSES)}, got {self.name!r}")
        if self.shift is not None:
            if self.shift not in PURPOSE_SHIFTS:
                raise ValueError(f"shift must be one of {sorted(PURPOSE_SHIFTS)}, got {self.shift!r}")
            if self.name not in ("table3", "dynamic") or self.purpose is None:
                raise ValueError(f"the {self.shift!r} shift does not apply to protocol {self.name!r} "
                                 "(shifts: table3 and dynamic; dynamic moves a mug, so not 'empty')")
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
        return PURPOSE_SHIFTS[self.shift][int(self.name == "dynamic")]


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


def mug_footprint(T_base_mug: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """``(centre (2,), radius)`` discs covering a standing mug: its body and its handle (along the mug's x;
    the disc holds the whole handle, ``handle_reach`` long and ``handle_width`` wide)."""
    xy, x = T_base_mug[:2, 3], T_base_mug[:2, 0] / max(np.linalg.norm(T_base_mug[:2, 0]), 1e-9)
    r_handle = float(np.hypot(MUG.handle_reach / 2, MUG.handle_width / 2))
    return [(xy, MUG.outer_radius), (xy + (MUG.outer_radius + MUG.handle_reach / 2) * x, r_handle)]


def distractor_boxes(scene) -> list[tuple[np.ndarray, np.ndarray]]:
    """World-frame ``(low (2,), high (2,))`` xy bounds of every active distractor and added object where it
    stands now (all its links): its real extent, where ``clutter_footprints``' disc about the base origin
    misses the parts of the duck and the lego brick off their origin (up to 2.2 cm)."""
    p, c, out = scene.p, scene.client, []
    for body in scene.distractor_bodies():
        boxes = [p.getAABB(body, link, physicsClientId=c) for link in range(-1, p.getNumJoints(body,
                 physicsClientId=c))]
        out.append((np.min([b[0][:2] for b in boxes], axis=0), np.max([b[1][:2] for b in boxes], axis=0)))
    return out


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


@dataclass
class Episode:
    """What one closed-loop trajectory runs on: the scene, the ur_rtde-style control / receive pair, the
    gripper, the camera, the policy, the loop configuration and the trajectory's random generator, and the
    judge (None: the grasp judge, ``run.sim_judge``). A perturbation or a shift replaces some of them
    (``Evaluator.run(perturb=...)``, ``lyrn_train.shifts``)."""

    scene: object
    control: object
    receive: object
    gripper: object
    camera: object
    policy: object
    config: object  # LoopConfig
    rng: np.random.Generator
    judge: Callable | None = None  # judge(LoopResult) -> dict with "success"


@dataclass
class TrajectoryResult:
    index: int
    scene: int
    n_mugs: int
    start: int
    success: bool
    status: str
    reason: str
    time_s: float
    converged: bool
    target_switches: int  # changes of the followed mug (instance under the chosen cluster)
    protective_stops: int
    no_target_frames: int
    frames: int
    pos_error_m: float | None
    V_abs: list = field(default_factory=list)  # per frame |V_hat - V| of the followed instance
    V_rel: list = field(default_factory=list)
    u_abs: list = field(default_factory=list)  # per frame mean_i |u_hat_i - u_i|
    u_rel: list = field(default_factory=list)
    retarget_frames: int | None = None  # dynamic: frames from the move to following a mug again
    moved: bool = False
    recoveries: int = 0  # blocked-motion recoveries (lifts) the policy started
    wall_s: float = 0.0
    perturbation: dict | None = None  # what the episode's perturbation measured (``Evaluator.run``)
    judge: dict | None = None  # the grasp judge's details (``lyrn_runtime.sim.judge.judge_grasp``)
    move: dict | None = None  # dynamic: where the followed mug went and when, or why it did not move
    shift: dict | None = None  # what the protocol's shift drew and measured (``lyrn_train.shifts``)

    def summary(self) -> dict:
        d = asdict(self)
        for k in ("V_abs", "V_rel", "u_abs", "u_rel"):
            v = d.pop(k)
            d[k.replace("_abs", "_mae").replace("_rel", "_mre")] = float(np.mean(v)) if v else None
        d["error_frames"] = len(self.V_abs)
        return d


class FollowedInstance:
    """Which mug the chosen cluster lies on: majority owner of its cells on the current IoC/owner map."""

    def __init__(self, scene, grid: int, input_size: int):
        self.scene, self.grid, self.input_size = scene, grid, input_size
        cal = scene.camera.calib
        self.cr = CropResize(cal.crop, cal.image_size, input_size)
        self.refresh()

    def refresh(self) -> None:
        cal = self.scene.camera.calib
        boxes = np.array([mug_box_input(cal.K, cal.T_base_cam, T, self.cr) for T in self.scene.mug_poses()])
        self.ioc, self.owner = ioc_and_owner(boxes, self.input_size, self.grid)

    def of(self, cmd) -> int | None:
        return majority_owner(cmd, self.owner)


def majority_owner(cmd, owner: np.ndarray) -> int | None:
    """The instance owning most cells of the command's chosen cluster on the ``owner`` map, or None."""
    if cmd.chosen is None or cmd.cells.shape[0] == 0:
        return None
    cells = cmd.cells[cmd.labels == cmd.chosen]
    owners = owner[cells[:, 0], cells[:, 1]]
    owners = owners[owners >= 0]
    if owners.size == 0:
        return None
    return int(np.bincount(owners).argmax())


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


class Evaluator:
    """Runs trajectories with one policy (one per worker process).

    Every trajectory runs in a fresh simulator from ``scene_factory`` (default ``SimScene()``): a PyBullet
    client reused across resets keeps contact and solver state from the trajectories before, so the same
    trajectory's outcome depended on which ones a worker had run first (trajectory 53 of table3: a
    converged miss alone, a timeout after trajectory 0). A fresh client costs about 0.25 s.

    A shifted protocol (``protocol.shift``) builds its scenes with the shift's factory (unless
    ``scene_factory`` is given) and wraps every episode with the shift's perturbation of the trajectory
    (before ``run``'s own ``perturb``)."""

    def __init__(self, model: str | None, oracle: bool, protocol: ProtocolConfig, threads: int = 1,
                 u_source: str = "network", control: dict | None = None,
                 scene_factory: Callable[[], object] | None = None):
        from lyrn_runtime.policy import OraclePolicy, Policy
        from lyrn_runtime.run import ORACLE_CONTROL
        from lyrn_runtime.sim.scene import SimScene

        self.protocol, self.oracle = protocol, oracle
        self.shift = None
        if protocol.shift is not None:
            from lyrn_train.shifts import get_shift  # lyrn_train.shifts builds on this module

            self.shift = get_shift(protocol.shift)
        self.scene_factory = scene_factory or (self.shift.scene_factory if self.shift else SimScene)
        self.scene = self.scene_factory()
        self._scene_used = False
        if oracle:
            self.policy = OraclePolicy(lambda: self.scene.mug_goals(),
                                       control=ControlConfig(**ORACLE_CONTROL))
            edge = get_preset("edge")  # the oracle sees no image; its cells are labelled at the edge grid
            self.grid, self.input_size = edge.grid, edge.input_size
        else:
            self.policy = Policy.load(
                model, threads=threads, u_source=u_source, control=ControlConfig(**(control or {}))
            )
            self.grid, self.input_size = self.policy.meta.grid, self.policy.meta.input_size
        calib = self.scene.camera.calib
        self.crop_resize = (
            CropResize(calib.crop, calib.image_size, self.input_size) if oracle else self.policy.crop_resize
        )
        # crop-only frames (lyrn_runtime/sim/camera.py): the network's pixels up to resampling, about half
        # the render time; False renders full frames at network_render_scale
        self.crop_only = True

    def run(self, tr: Trajectory, on_frame: Callable | None = None, perturb=None) -> TrajectoryResult:
        """One trajectory. ``on_frame(follow, cmd, k, q, t)``, if given, is called after each policy step
        with the ``FollowedInstance`` map, the ``Command``, the followed mug ``k`` (or None), q (6,) rad
        and the robot time (s): the hook of the diagnostic scripts under ``benchmarks/``. ``perturb``, if
        given, is an object whose ``wrap(episode)`` returns the ``Episode`` the loop runs on (the interfaces
        it wants to replace, e.g. ``lyrn_train.faults``' injected faults) and whose ``result(res, episode)``
        returns a dict stored as ``TrajectoryResult.perturbation``."""
        from lyrn_runtime.loop import LoopConfig, LoopRunner
        from lyrn_runtime.run import sim_judge, sim_reach_probe
        from lyrn_runtime.sim.rtde import connect_sim

        if self._scene_used:  # a fresh simulator: no state carried over from the trajectories before
            self.scene.close()
            self.scene = self.scene_factory()
        self._scene_used = True
        scene, p = self.scene, self.protocol
        scene.reset(tr.scene_seed, n_mugs=tr.n_mugs)
        rng = np.random.default_rng([tr.scene_seed, tr.start])
        table = scene.camera.calib.table_height

        def collides(q):
            scene.set_q(q)
            return scene.in_collision()

        q0 = sample_start_q(rng, StartPoseConfig(), collides, table)
        if q0 is None:
            raise RuntimeError(f"no start pose for trajectory {tr.index}")
        scene.set_q(q0)
        ctrl, recv, grip = connect_sim(scene)
        scene.camera.set_network_view(self.crop_resize, self.crop_only)
        follow = FollowedInstance(scene, self.grid, self.input_size)
        tcp = self.policy.T_flange_tcp
        errs = {"V_abs": [], "V_rel": [], "u_abs": [], "u_rel": []}
        dyn = {"t_move": rng.uniform(*p.move_time), "moved": False, "frames_since": 0, "retarget": None,
               "spots": tr.move_spots, "blocked": 0}

        switches = {"prev": None, "n": 0}
        lifts = {"on": False, "n": 0}

        def record(frame, cmd, q, t):
            lifting = recovery_phase(cmd) == LIFTING
            lifts["n"] += int(lifting and not lifts["on"])
            lifts["on"] = lifting
            k = cmd.chosen if self.oracle else follow.of(cmd)
            if k is not None:
                switches["n"] += int(switches["prev"] is not None and k != switches["prev"])
                switches["prev"] = k
            if p.moves_mug:
                self._dynamic_step(dyn, cmd, k, t, rng)
            if on_frame is not None:
                on_frame(follow, cmd, k, q, t)
            if self.oracle or k is None or cmd.u_hat is None or cmd.clf is None:
                return
            V, u = clf_control(q, scene.mug_goals()[k], tcp=tcp)
            errs["V_abs"].append(abs(cmd.clf - V))
            errs["V_rel"].append(abs(cmd.clf - V) / (abs(V) + MRE_EPS))
            du = np.abs(cmd.u_hat - u)
            errs["u_abs"].append(float(du.mean()))
            errs["u_rel"].append(float(np.mean(du / (np.abs(u) + MRE_EPS))))

        self._follow = follow
        cfg = LoopConfig(period=ctrl.robot.period, max_time=p.max_time)
        ep = Episode(scene, ctrl, recv, grip, scene.camera, self.policy, cfg, rng)
        shifted = None if self.shift is None else self.shift.perturbation(tr)
        if shifted is not None:
            ep = shifted.wrap(ep)
        if perturb is not None:
            ep = perturb.wrap(ep)
        t0 = time.monotonic()
        with LoopRunner(
            ep.control,
            ep.receive,
            ep.camera,
            ep.policy,
            gripper=ep.gripper,
            config=ep.config,
            clock=lambda: scene.time,
            on_frame=record,
            judge=ep.judge if ep.judge is not None else sim_judge(scene, table),
            tcp=tcp,
            on_reach_end=sim_reach_probe(scene, tcp),
        ) as runner:
            res = runner.run()
        j = res.judge or {}
        return TrajectoryResult(
            index=tr.index,
            scene=tr.scene,
            n_mugs=tr.n_mugs,
            start=tr.start,
            success=bool(res.success),
            status=res.status,
            reason=res.reason,
            time_s=res.time_s,
            converged=res.status == "converged",
            target_switches=switches["n"],
            protective_stops=int(ctrl.robot.n_protective_stops),
            no_target_frames=int(res.status_counts.get("no_target", 0)),
            frames=res.frames,
            pos_error_m=j.get("pos_error_m"),
            retarget_frames=dyn["retarget"],
            moved=dyn["moved"],
            recoveries=lifts["n"],
            wall_s=time.monotonic() - t0,
            perturbation=None if perturb is None else perturb.result(res, ep),
            judge=res.judge,
            move=_move_record(dyn, tr, res) if p.moves_mug else None,
            shift=None if shifted is None else shifted.result(res, ep),
            **errs,
        )

    def _dynamic_step(self, dyn: dict, cmd, k: int | None, t: float, rng) -> None:
        """The move: at the first frame at or after ``t_move`` on which the policy follows a mug, that mug
        goes to its first usable planned spot (``planned_move``; a trajectory without a plan draws one with
        ``free_spot``); while the arm covers every spot, the next frames try again. Then the re-target
        count: frames until the chosen cluster lies on a mug again."""
        if not dyn["moved"]:
            if t >= dyn["t_move"] and k is not None:
                T0 = self.scene.mug_poses()[k]
                if dyn["spots"]:
                    spots = dyn["spots"][k] if k < len(dyn["spots"]) else ()
                    hit = planned_move(self.scene, k, spots, self.protocol.move_clearance)
                else:
                    T = free_spot(self.scene, k, rng, self.protocol.move_distance)  # moves the mug
                    hit = None if T is None else (None, T)
                if hit is None:
                    dyn["blocked"] += 1
                    return
                self._follow.refresh()
                dyn.update(moved=True, moved_mug=k, t_moved=t, spot=hit[0], from_xy=T0[:2, 3],
                           to_xy=hit[1][:2, 3])
            return
        if dyn["retarget"] is None:
            dyn["frames_since"] += 1
            if k is not None:  # the chosen cluster lies on a mug again (at its current place)
                dyn["retarget"] = dyn["frames_since"]


def _move_record(dyn: dict, tr: Trajectory, res) -> dict:
    """``TrajectoryResult.move``: the plan's seed record, the move (time s, mug, spot index, from / to xy m,
    distance m, frames on which the arm covered every spot) or ``why_not``."""
    out = {"scene_seed": tr.scene_seed, "redrawn_from": list(tr.redrawn_from), "planned": bool(tr.move_spots),
           "t_move_s": float(dyn["t_move"]), "blocked_frames": int(dyn["blocked"])}
    if dyn["moved"]:
        a, b = np.asarray(dyn["from_xy"], float), np.asarray(dyn["to_xy"], float)
        return {**out, "moved": True, "t_s": float(dyn["t_moved"]), "mug": int(dyn["moved_mug"]),
                "spot": dyn["spot"], "from_xy": a.tolist(), "to_xy": b.tolist(),
                "distance_m": float(np.linalg.norm(b - a))}
    if dyn["blocked"]:
        why = f"the arm covered every planned spot on {dyn['blocked']} frames until the reach ended"
    elif res.time_s < dyn["t_move"]:
        why = f"the reach ended ({res.status}) at {res.time_s:.2f} s, before the move time"
    else:
        why = "the policy followed no mug from the move time to the end of the reach"
    return {**out, "moved": False, "why_not": why}


# --- aggregation -------------------------------------------------------------------------------------
def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def aggregate(results: list[dict]) -> dict:
    """Per mug count and overall: GSS (%), MAE/MRE of V and u (frame-weighted means over trajectories),
    median time to converge, target switches, protective stops, no_target frames."""

    def block(rs):
        if not rs:
            return None
        n_err = sum(r["error_frames"] for r in rs)

        def fw(key):  # frame-weighted mean of per-trajectory means
            tot = sum(r[key] * r["error_frames"] for r in rs if r[key] is not None)
            return tot / n_err if n_err else None

        conv = [r["time_s"] for r in rs if r["converged"]]
        ret = [r["retarget_frames"] for r in rs if r.get("moved")]
        return {
            "trajectories": len(rs),
            "successes": sum(r["success"] for r in rs),
            "GSS_percent": 100.0 * sum(r["success"] for r in rs) / len(rs),
            "GSS_ci95": wilson_interval(sum(r["success"] for r in rs), len(rs)),
            "V_mae": fw("V_mae"),
            "u_mae": fw("u_mae"),
            "V_mre": fw("V_mre"),
            "u_mre": fw("u_mre"),
            "converged": len(conv),
            "time_to_converge_median_s": float(np.median(conv)) if conv else None,
            "target_switches_mean": _mean([r["target_switches"] for r in rs]),
            "protective_stops": sum(r["protective_stops"] for r in rs),
            "no_target_frames_mean": _mean([r["no_target_frames"] for r in rs]),
            "recoveries": sum(r.get("recoveries", 0) for r in rs),
            "trajectories_with_recovery": sum(r.get("recoveries", 0) > 0 for r in rs),
            "moved": len(ret),
            "retargeted": sum(x is not None for x in ret),
            "retarget_frames_median": float(np.median([x for x in ret if x is not None]))
            if any(x is not None for x in ret)
            else None,
        }

    counts = sorted({r["n_mugs"] for r in results})
    return {
        "per_mug_count": {str(n): block([r for r in results if r["n_mugs"] == n]) for n in counts},
        "overall": block(results),
    }


def _f(v, fmt="{:.3f}"):
    return "-" if v is None else fmt.format(v)


def _ci(b: dict) -> str:
    lo, hi = b.get("GSS_ci95") or wilson_interval(b["successes"], b["trajectories"])
    return f"{lo:.1f}-{hi:.1f}"


def markdown_table(summary: dict, title: str) -> str:
    rows = [
        f"### {title}",
        "",
        "| # objs | MAE V | MAE u | MRE V | MRE u | GSS (%) | 95 % CI | trajectories "
        "| t converge (s, median) | target switches (mean) | protective stops | no_target frames (mean) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    blocks = list(summary["per_mug_count"].items()) + [("All", summary["overall"])]
    for name, b in blocks:
        rows.append(
            f"| {name} | {_f(b['V_mae'], '{:.4f}')} | {_f(b['u_mae'])} | {_f(b['V_mre'], '{:.2f}')} | "
            f"{_f(b['u_mre'], '{:.2f}')} | {b['GSS_percent']:.1f} | {_ci(b)} | {b['trajectories']} | "
            f"{_f(b['time_to_converge_median_s'], '{:.2f}')} | {_f(b['target_switches_mean'], '{:.2f}')} | "
            f"{b['protective_stops']} | {_f(b['no_target_frames_mean'], '{:.1f}')} |"
        )
    o = summary["overall"]
    if o.get("recoveries"):
        rows += ["", f"Blocked-motion recovery: {o['recoveries']} lifts in {o['trajectories_with_recovery']} "
                 f"trajectories."]
    if o.get("moved"):
        rows += [
            "",
            f"Dynamic: mug moved in {o['moved']} trajectories, re-targeted in {o['retargeted']}, "
            f"median {_f(o['retarget_frames_median'], '{:.0f}')} frames (50 Hz) to re-target.",
        ]
    return "\n".join(rows) + "\n"


# --- running -----------------------------------------------------------------------------------------
_W: dict = {}


def _init(model, oracle, protocol_dict, threads, u_source, control):
    protocol = ProtocolConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in protocol_dict.items()})
    _W["ev"] = Evaluator(model, oracle, protocol, threads, u_source, control)


def _run_one(tr_dict) -> dict:
    return _W["ev"].run(Trajectory(**tr_dict)).summary()


def evaluate_closed_loop(
    model: str | None,
    oracle: bool,
    protocol: ProtocolConfig,
    workers: int = 1,
    limit: int | None = None,
    progress: bool = True,
    u_source: str = "network",
    on_result=None,
    control: dict | None = None,
) -> dict:
    """Run the protocol's trajectories (the first ``limit``); ``on_result(partial_output)`` is called after
    each trajectory with the output so far (the command uses it to keep the JSON file current).
    ``control``: ``ControlConfig`` field overrides for the network policy (the oracle keeps its own)."""
    if control and not oracle:
        ControlConfig(**control)  # fail here, with the field's message, not inside a worker
    trs = trajectories(protocol)
    if limit is not None:
        trs = trs[:limit]
    args = (model, oracle, asdict(protocol), 1, u_source, control)
    t0 = time.monotonic()
    results = []
    sink = None if progress else open("/dev/null", "w")
    label = protocol.name if protocol.shift is None else f"{protocol.name}, shift {protocol.shift}"
    with click.progressbar(length=len(trs), label=f"closed loop ({label})", file=sink, show_pos=True) as bar:
        if workers <= 1:
            _init(*args)
            it = (_run_one(asdict(t)) for t in trs)
            pool = None
        else:
            pool = mp.get_context("fork").Pool(workers, initializer=_init, initargs=args)
            it = pool.imap_unordered(_run_one, [asdict(t) for t in trs])
        try:
            quiet_tty = progress and not sys.stdout.isatty()
            for r in it:
                results.append(r)
                bar.update(1)
                if on_result is not None:
                    on_result(_output(results, protocol, oracle, model, limit, u_source, workers, t0,
                                      len(trs), control))
                if quiet_tty:  # a log file gets one line per trajectory instead of a progress bar
                    ok = sum(x["success"] for x in results)
                    gss = 100 * ok / len(results)
                    print(f"[{len(results)}/{len(trs)}] #{r['index']} mugs {r['n_mugs']} {r['status']} "
                          f"success={r['success']} t={r['time_s']:.1f}s  running GSS {gss:.1f}%", flush=True)
        finally:
            if pool is not None:
                pool.terminate()
                pool.join()
    return _output(results, protocol, oracle, model, limit, u_source, workers, t0, len(trs), control)


def _control_dict(control: dict | None) -> dict:
    """The network policy's effective ``ControlConfig`` (defaults plus overrides), JSON-ready."""
    d = asdict(ControlConfig(**(control or {})))
    return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in d.items()}


def _shift_record(protocol: ProtocolConfig) -> dict | None:
    """The JSON's ``shift``: the shift's name, description and parameters, or None."""
    if protocol.shift is None:
        return None
    from lyrn_train.shifts import get_shift

    return get_shift(protocol.shift).record()


def _output(results, protocol, oracle, model, limit, u_source, workers, t0, n_total, control=None) -> dict:
    results = sorted(results, key=lambda r: r["index"])
    return {
        "protocol": asdict(protocol),
        "shift": _shift_record(protocol),
        "mode": "oracle" if oracle else "network",
        "model": model,
        "limit": limit,
        "u_source": None if oracle else u_source,
        "control_overrides": None if oracle else dict(control or {}),
        "control": None if oracle else _control_dict(control),
        "workers": workers,
        "complete": len(results) == n_total,
        "wall_s": time.monotonic() - t0,
        "summary": aggregate(results),
        "trajectories": results,
    }


def parse_control_overrides(items) -> dict:
    """``["v_settle=1e-3", "k_settle=25"]`` -> ``{"v_settle": 0.001, "k_settle": 25}`` (ints stay ints)."""
    out = {}
    for item in items:
        name, sep, value = str(item).partition("=")
        if not sep or not name.strip():
            raise click.UsageError(f"--control expects FIELD=VALUE, got {item!r}")
        try:
            v = float(value)
        except ValueError:
            raise click.UsageError(f"--control {name}: {value!r} is not a number") from None
        out[name.strip()] = int(v) if v.is_integer() and "." not in value and "e" not in value.lower() else v
    return out


@click.command("closed-loop")
@click.option(
    "--model", type=click.Path(exists=True, dir_okay=False), help="ONNX model (from 'lyrn export')."
)
@click.option("--oracle", is_flag=True, help="Run the ground-truth cLf controller instead of a model.")
@click.option(
    "--protocol",
    type=click.Choice(sorted(PROTOCOLS)),
    default="table3",
    show_default=True,
    help="table3: 40 scenes x 10 starts; dynamic: 40 trajectories with a mug moved mid-reach; dev: 40 other "
    "scenes x 2 starts, for tuning settings; dev-dynamic: dynamic on other scenes, for tuning.",
)
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes.")
@click.option(
    "--u-source",
    type=click.Choice(["network", "gradient", "blend"]),
    default="network",
    show_default=True,
    help="Policy's u: the network's u head (paper), eq. 5 on the q-gradient of the predicted V, "
    "or their mean.",
)
@click.option(
    "--limit", type=int, default=None, help="Run only the first N trajectories (balanced over counts)."
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Summary + per-trajectory results; a Markdown table is written next to it (.md) "
    "[default: out/<protocol>[-<shift>].json].",
)
@click.option("--v-converged", type=float, default=None,
              help="Override the network policy's threshold on predicted V for convergence "
              "(default: ControlConfig's); shorthand for --control v_converged=X.")
@click.option("--control", "control_kv", multiple=True, metavar="FIELD=VALUE",
              help="Override a ControlConfig field of the network policy, e.g. --control v_settle=1e-3 "
              "(repeatable; numbers only).")
@click.option("--shift", "shift_name", type=click.Choice(sorted(PURPOSE_SHIFTS)), default=None,
              help="Run the protocol (table3 or dynamic) under a distribution shift of lyrn_train.shifts, on "
              "scenes of its own: colour, lookalikes, light, camera-error (1.5 deg, 1 cm), occlusion (up to "
              "25 % of the crop), far, packed (4 mugs), empty (no mug: success = no motion; table3 only).")
def closed_loop_cmd(model, oracle, protocol, workers, limit, u_source, json_path, v_converged, control_kv,
                    shift_name):
    """Closed-loop reach-and-grasp evaluation in the simulator (paper Table III protocol)."""
    if not oracle and not model:
        raise click.UsageError("give --model PATH or --oracle")
    json_path = json_path or str(Path("out") / f"{protocol}{'-' + shift_name if shift_name else ''}.json")
    cfg = PROTOCOLS[protocol]
    if shift_name is not None:
        from lyrn_train.shifts import get_shift

        try:
            cfg = get_shift(shift_name).protocol(cfg)
        except ValueError as e:
            raise click.UsageError(f"--shift: {e}") from None
    if limit is not None and limit < 1:
        raise click.UsageError("--limit must be >= 1")
    control = parse_control_overrides(control_kv)
    if v_converged is not None:
        control["v_converged"] = v_converged
    try:
        ControlConfig(**control)  # validate names and ranges before any worker starts
    except (TypeError, ValueError) as e:
        raise click.UsageError(f"--control: {e}") from None
    def save(out):  # after every trajectory: an interrupted run keeps what it measured
        atomic_write_text(json_path, json.dumps(out, indent=1))

    out = evaluate_closed_loop(
        model, oracle, cfg, workers=workers, limit=limit, u_source=u_source, on_result=save, control=control,
    )
    save(out)
    name = "oracle" if oracle else Path(model).name
    shift = "" if out["shift"] is None else f", shift {shift_name} ({out['shift']['description']})"
    title = f"{name}: protocol {protocol}{shift}, {len(out['trajectories'])} trajectories"
    md = markdown_table(out["summary"], title)
    atomic_write_text(Path(json_path).with_suffix(".md"), md)
    click.echo(md)
    o = out["summary"]["overall"]
    click.echo(f"GSS {o['GSS_percent']:.1f}% over {o['trajectories']} trajectories in {out['wall_s']:.0f} s; "
               f"wrote {json_path} and {Path(json_path).with_suffix('.md')}")
