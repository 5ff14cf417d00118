"""One simulated episode's loop: ``sim_runner`` wires a ``LoopRunner`` to a ``SimScene`` the one way that
``lyrn run --sim`` and the evaluation (``lyrn_train.evaluator``) both use: the scene's clock, its camera
(or a wrapper of it), the simulator's grasp judge and the reach probe that records the tcp's error to the
nearest goal before the grasp moves the mug.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lyrn_runtime.kinematics import forward_kinematics
from lyrn_runtime.loop import LoopConfig, LoopResult, LoopRunner


def sim_reach_probe(scene, tcp: np.ndarray):
    """``on_reach_end``: the nearest mug and the tcp's position / axis error to its goal at the reach end."""

    def probe(res: LoopResult) -> dict:
        goals = scene.mug_goals()
        if not res.q_final or not goals:
            return {}
        T = forward_kinematics(np.asarray(res.q_final), tcp)
        d = [float(np.linalg.norm(T[:3, 3] - G[:3, 3])) for G in goals]
        i = int(np.argmin(d))
        ang = float(np.degrees(np.arccos(np.clip(T[:3, 2] @ goals[i][:3, 2], -1.0, 1.0))))
        return {"mug": i, "pos_error_m": d[i], "axis_error_deg": ang}

    return probe


def sim_judge(scene, table_height: float, config=None):
    """``judge(result)``: the simulator's grasp judge (``lyrn_runtime.sim.judge.judge_grasp``): success =
    converged, grasped, and over the judge's hold window the followed mug lifted, touched by both fingers
    and upright, by the thresholds of ``config`` (a ``JudgeConfig``; its defaults when None); the reach
    errors come from ``sim_reach_probe``."""
    from lyrn_runtime.sim.judge import grasp_judge

    return grasp_judge(scene, table_height, config)


def sim_runner(scene, control, receive, policy, config: LoopConfig, camera=None, gripper=None,
               on_frame: Callable | None = None, judge: Callable | None = None) -> LoopRunner:
    """The ``LoopRunner`` of one simulated episode: ``control`` / ``receive`` (``connect_sim``'s twins, or
    wrappers of them), ``camera`` (default ``scene.camera``), the scene's clock, ``judge`` (default
    ``sim_judge`` at the calibrated table height) and ``sim_reach_probe`` for the policy's tool frame."""
    tcp = policy.T_flange_tcp
    return LoopRunner(
        control, receive, scene.camera if camera is None else camera, policy, gripper=gripper, config=config,
        clock=lambda: scene.time, on_frame=on_frame,
        judge=judge if judge is not None else sim_judge(scene, scene.camera.calib.table_height),
        tcp=tcp, on_reach_end=sim_reach_probe(scene, tcp),
    )
