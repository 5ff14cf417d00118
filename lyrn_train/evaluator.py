"""One closed-loop trajectory in the simulator: the ``Evaluator`` (a policy, a fresh simulator per trajectory,
the protocol's moves and shifts, the judge), the ``Episode`` it runs on and the ``TrajectoryResult`` it
returns. The protocols are in ``lyrn_train.protocols``; running many and reporting, in
``lyrn_train.closed_loop``."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from lyrn_runtime.control import ControlConfig
from lyrn_runtime.lyapunov import clf_control
from lyrn_runtime.policy import LIFTING, recovery_phase
from lyrn_runtime.preprocess import CropResize
from lyrn_train.labels import ioc_and_owner, mug_box_input
from lyrn_train.presets import get_preset
from lyrn_train.protocols import ProtocolConfig, Trajectory, free_spot, planned_move
from lyrn_train.sampling import (
    StartPoseConfig,
    sample_start_q,
)

MRE_EPS = 1e-3  # paper IV-C


@dataclass
class Episode:
    """What one closed-loop trajectory runs on: the scene, the ur_rtde-style control / receive pair, the
    gripper, the camera, the policy, the loop configuration and the trajectory's random generator, the
    judge (None: the grasp judge, ``run.sim_judge``) and ``sim``, the simulated controller behind the
    interfaces (``lyrn_runtime.sim.rtde.SimRobot``: period, stops; for perturbations only, the loop never
    sees it). A perturbation or a shift replaces some of them (``Evaluator.run(perturb=...)``,
    ``lyrn_train.shifts``)."""

    scene: object
    control: object
    receive: object
    gripper: object
    camera: object
    policy: object
    config: object  # LoopConfig
    rng: np.random.Generator
    judge: Callable | None = None  # judge(LoopResult) -> dict with "success"
    sim: object = None  # SimRobot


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
    scene_seed: int | None = None  # the scene's seed (``Trajectory.scene_seed``): what ``--resume`` matches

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
        from lyrn_runtime.policy import OraclePolicy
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
            from lyrn_runtime.pose_model import load_policy  # a LyRN Policy, or PBVS for a pose model

            self.policy = load_policy(model, calib=self.scene.camera.calib, threads=threads,
                                      u_source=u_source, control=ControlConfig(**(control or {})))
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
        from lyrn_runtime.loop import LoopConfig
        from lyrn_runtime.sim.episode import sim_runner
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
        conn = connect_sim(scene)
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
        cfg = LoopConfig(period=conn.sim.period, max_time=p.max_time)
        ep = Episode(scene, conn.control, conn.receive, conn.gripper, scene.camera, self.policy, cfg, rng,
                     sim=conn.sim)
        shifted = None if self.shift is None else self.shift.perturbation(tr)
        if shifted is not None:
            ep = shifted.wrap(ep)
        if perturb is not None:
            ep = perturb.wrap(ep)
        t0 = time.monotonic()
        with sim_runner(scene, ep.control, ep.receive, ep.policy, ep.config, camera=ep.camera,
                        gripper=ep.gripper, on_frame=record, judge=ep.judge) as runner:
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
            protective_stops=int(conn.sim.n_protective_stops),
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
            scene_seed=int(tr.scene_seed),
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
