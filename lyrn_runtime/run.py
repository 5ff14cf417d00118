"""``lyrn run``: the closed loop in the simulator (``--sim``) or on a real UR5 (``--robot ur-rtde://HOST``).

Simulator: a scene of 1-4 mugs from ``--seed``, a random start near home, the ONNX policy (``--model``)
or the ground-truth cLf of the mug with the smallest V (``--oracle``), the ``LoopRunner`` at 500 Hz with
the camera at 50 Hz, then a judge: success = the reach converged, the gripper opened in the cavity and
the mug was lifted (its bottom >= 5 cm above the table after the hold). ``--video`` writes the annotated
video of ``lyrn_runtime.overlay.VideoOverlay``: the camera view with the kept cells coloured by cluster
(paper Fig. 1e) and the followed one marked, a third-person view, a legend, and traces of the followed
cluster's V and of max |qd| on the run's time axis.
JSON keys: ``LoopResult.to_dict()`` plus ``judge`` (``pos_error_m``, ``axis_error_deg``, ``mug``,
``mug_height_m``, ``success``), ``mode``, ``seed``, ``mugs``, ``model``.

Real arm (``--robot ur-rtde://HOST``): the camera (``--camera``), the calibration and the model, and the
gripper (``--gripper``): ``robotiq``, a Robotiq 2F-85 through the URCap's socket (``--gripper-host``, default
the robot's host, ``--gripper-port`` 63352), activated and closed before the reach; success = converged,
grasped and an object still between the fingers after the lift (``judge.object_held``). ``none``: a
reach-only run that ends at convergence (``REACHED``, ``success`` null). JSON keys: ``LoopResult.to_dict()``
plus ``mode``, ``robot``, ``model``, ``gripper``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from contextlib import ExitStack

import click
import numpy as np

from lyrn_runtime.control import ControlConfig, parse_overrides
from lyrn_runtime.errors import LyrnError
from lyrn_runtime.gripper import GripperError, GripperKind, RobotiqConfig, open_robotiq
from lyrn_runtime.loop import LoopConfig, LoopResult, LoopRunner
from lyrn_runtime.overlay import PALETTE, VideoOverlay  # noqa: F401  (re-exported: the run's video overlay)
from lyrn_runtime.precision import PRECISIONS, PrecisionError
from lyrn_runtime.precision import variant as precision_variant
from lyrn_runtime.sim.episode import sim_judge, sim_reach_probe  # noqa: F401  (re-exported)

#: The oracle's V is exact, so it may wait for a tighter convergence than the network's default.
ORACLE_CONTROL = dict(v_converged=2e-5, k_converged=3, v_settle=0.0)  # the exact cLf never stalls


def run_sim(
    model: str | None = None,
    mugs: int = 1,
    seed: int = 0,
    oracle: bool = False,
    video: str | None = None,
    gui: bool = False,
    calibration: str | None = None,
    threads: int = 2,
    max_time: float = LoopConfig.max_time,
    render_scale: float | None = None,
    control: ControlConfig | None = None,
    scene=None,
) -> dict:
    """One simulated episode; returns the JSON-able summary. ``scene``: reuse a ``SimScene``."""
    from lyrn_runtime.calibration_file import load as load_calibration
    from lyrn_runtime.policy import OraclePolicy
    from lyrn_runtime.pose_model import load_policy
    from lyrn_runtime.preprocess import CropResize
    from lyrn_runtime.sim.episode import sim_runner
    from lyrn_runtime.sim.oracle import random_start
    from lyrn_runtime.sim.rtde import connect_sim
    from lyrn_runtime.sim.scene import SimScene

    if not oracle and model is None:
        raise click.UsageError("give --model PATH (an ONNX file from 'lyrn export') or --oracle")
    calib = load_calibration(calibration)
    own = scene is None
    scene = SimScene(calib=calib, gui=gui) if own else scene
    try:
        scene.reset(seed, n_mugs=mugs)
        random_start(scene, np.random.default_rng([seed, 7]), 0.35)
        conn = connect_sim(scene)
        if oracle:
            policy = OraclePolicy(scene.mug_goals, control=control or ControlConfig(**ORACLE_CONTROL))
            crop, grid, input_size = calib.crop, 1, 128
        else:
            policy = load_policy(model, calib=calib, threads=threads, control=control)  # LyRN or PBVS
            crop, grid, input_size = policy.meta.crop, policy.meta.grid, policy.meta.input_size
        # without a video or a set scale only the crop is rendered, at the network input (sim/camera.py);
        # otherwise the full frame, just large enough (TinyRenderer cost grows with the pixel count)
        crop_only = video is None and render_scale is None
        cr = CropResize(crop, calib.image_size, input_size) if oracle else policy.crop_resize
        scene.camera.set_network_view(cr, crop_only)
        if not crop_only:
            scene.camera.scale = render_scale or max(scene.camera.scale, 0.3)
        scale = input_size / crop[2] if crop_only else scene.camera.scale  # the frames' scale
        overlay = None
        if video:
            from lyrn_runtime.sim.overview import overview_image

            def view(size):
                return overview_image(scene, size)

            overlay = VideoOverlay(crop, calib.image_size, grid, overview=view, keep=2)  # 25 fps
        cfg = LoopConfig(period=conn.sim.period, max_time=max_time)
        with sim_runner(scene, conn.control, conn.receive, policy, cfg, gripper=conn.gripper,
                        on_frame=overlay) as runner:
            res = runner.run()
        if overlay is not None:
            overlay.write(video)
        out = {
            "mode": "oracle" if oracle else "network",
            "model": None if oracle else str(model),
            "seed": seed,
            "mugs": mugs,
            "render_scale": scale,
            **res.to_dict(),
        }
        return out
    finally:
        if own:
            scene.close()


def summary_line(d: dict) -> str:
    j = d.get("judge") or {}
    pe, ang, v = j.get("pos_error_m"), j.get("axis_error_deg"), d.get("final_V")
    err = "n/a" if pe is None else f"{1e3 * pe:.1f} mm"
    if ang is not None:
        err += f" / {ang:.1f} deg"
    why = f": {d['reason']}" if d.get("reason") else ""
    if d.get("gripper") == str(GripperKind.NONE):
        why += "; reach only (--gripper none): no grasp"
    v_txt = "n/a" if v is None else f"{v:.2e}"
    if d.get("success") is None and d["status"] == "converged":
        verdict = "REACHED"
    else:
        verdict = "SUCCESS" if d.get("success") else "FAIL"
    return (
        f"{verdict} ({d['status']}{why})  time {d['time_s']:.2f} s"
        f"  final error {err}  final V {v_txt}  frames {d['frames']}  wall-clock rates (simulation and "
        f"rendering included): loop {d['loop_hz']:.0f} Hz, frames {d['policy_hz']:.0f} Hz"
    )


class CropMismatchError(LyrnError):
    """The calibration file's crop is not the crop the model was trained on."""


def check_crop(meta, calib) -> None:
    """Raise ``CropMismatchError`` unless the calibration's crop, relative to its image size, is the model's
    (``lyrn.crop`` of ``lyrn.full_size``) within one pixel: the network only knows the view it was trained
    on, so a different crop is a different camera setup, not a setting to override."""
    sx, sy = meta.full_size[0] / calib.image_size[0], meta.full_size[1] / calib.image_size[1]
    mapped = (calib.crop[0] * sx, calib.crop[1] * sy, calib.crop[2] * sx, calib.crop[3] * sy)
    if max(abs(a - b) for a, b in zip(mapped, meta.crop, strict=True)) > 1.0 or abs(sx - sy) > 0.02 * sx:
        raise CropMismatchError(
            f"the calibration's crop {list(calib.crop)} of a {calib.image_size[0]}x{calib.image_size[1]} "
            f"frame is not the model's crop {list(meta.crop)} of {meta.full_size[0]}x{meta.full_size[1]}: "
            "recalibrate with the model's crop or train a model for this view"
        )


def gripper_judge(gripper) -> Callable[[LoopResult], dict]:
    """``judge(result)`` of a real grasp: success = converged, the grasp sequence done (``grasped``) and the
    gripper still reporting an object between its fingers after the lift and hold (``object_held``)."""

    def judge(res: LoopResult) -> dict:
        held = bool(res.grasped and gripper.object_detected())
        return {"success": res.status == "converged" and held, "object_held": held}

    return judge


def run_robot(
    robot: str, camera: str, calibration: str, model: str, threads: int = 2,
    max_time: float = LoopConfig.max_time, gripper: str = GripperKind.ROBOTIQ,
    gripper_host: str | None = None, gripper_port: int = RobotiqConfig.port,
    control: ControlConfig | None = None,
) -> dict:
    """One run on the real arm. ``gripper``: ``robotiq`` (activated and closed before the reach, opened
    in the cavity on convergence) or ``none`` (reach only: the run ends at convergence, ``success`` None).
    The camera and the gripper are ready before the RTDE connection arms the watchdog, which the loop then
    kicks from its first period."""
    from lyrn_runtime.calibration_file import load as load_calibration
    from lyrn_runtime.camera import OpenCVCamera
    from lyrn_runtime.pose_model import load_policy
    from lyrn_runtime.robot import connect, parse_url
    from lyrn_runtime.undistort import Undistorter

    kind = GripperKind(gripper)
    url = parse_url(robot)  # RobotURLError (one line in the CLI) before anything connects
    calib = load_calibration(calibration)
    policy = load_policy(model, calib=calib, threads=threads, control=control)  # LyRN or PBVS
    check_crop(policy.meta, calib)
    with ExitStack() as stack:
        # frames at the calibrated size, undistorted by a remap built once (lyrn_runtime/undistort.py):
        # the network was trained on the pinhole view the calibration's K describes
        w, h = calib.image_size
        cam = OpenCVCamera(camera, width=w, height=h, undistort=Undistorter.from_calibration(calib))
        stack.callback(cam.close)
        grip = None
        if kind is GripperKind.ROBOTIQ:
            try:
                grip = open_robotiq(RobotiqConfig(gripper_host or url.host, gripper_port))
            except GripperError as e:
                raise GripperError(f"{e} (a run without a gripper: --gripper none)") from e
            stack.callback(grip.disconnect)
        conn = stack.enter_context(connect(robot))  # RobotConnectionError names the host
        cfg = LoopConfig(period=1.0 / float(url.frequency), max_time=max_time, watchdog_hz=url.watchdog)
        judge = gripper_judge(grip) if grip is not None else None
        with LoopRunner(
            conn.control, conn.receive, cam, policy, gripper=grip, config=cfg, judge=judge
        ) as runner:
            res = runner.run()
    return {"mode": "robot", "robot": robot, "model": model, "gripper": str(kind), **res.to_dict()}


@click.command("run")
@click.option("--sim", is_flag=True, help="Run in the PyBullet simulator (headless unless --gui).")
@click.option("--robot", help="A real UR5: ur-rtde://HOST (needs --camera, --calibration and --model).")
@click.option("--camera", help="OpenCV device index or video file (real robot).")
@click.option("--model", type=click.Path(exists=True, dir_okay=False), help="ONNX model from 'lyrn export'.")
@click.option("--precision", type=click.Choice(PRECISIONS), default="fp32", show_default=True,
              help="int8: run MODEL-int8.onnx beside --model (lyrn quantize), checked to be made from it.")
@click.option(
    "--mugs", default=1, show_default=True, type=click.IntRange(1, 4), help="Mugs in the scene (sim)."
)
@click.option("--seed", default=0, show_default=True, type=int, help="Scene and start-pose seed (sim).")
@click.option(
    "--oracle", is_flag=True, help="Follow the ground-truth cLf of the min-V mug instead of the network."
)
@click.option("--video", type=click.Path(dir_okay=False), help="Write an annotated mp4 here (sim).")
@click.option(
    "--json", "json_path", type=click.Path(dir_okay=False), help="Write the summary here (JSON, SI units)."
)
@click.option("--gui", is_flag=True, help="Show the PyBullet GUI (sim).")
@click.option(
    "--calibration",
    type=click.Path(exists=True, dir_okay=False),
    help="Calibration JSON [default: the shipped simulated camera].",
)
@click.option(
    "--threads", default=2, show_default=True, type=click.IntRange(1, 64), help="onnxruntime threads."
)
@click.option(
    "--max-time",
    default=LoopConfig.max_time,
    show_default=True,
    type=click.FloatRange(0.1, 3600),
    help="Give up after this many seconds of robot time.",
)
@click.option(
    "--gripper",
    "gripper_kind",
    type=click.Choice([k.value for k in GripperKind]),
    default=GripperKind.ROBOTIQ.value,
    show_default=True,
    help="Gripper on the real arm: a Robotiq 2F-85 through its URCap socket, or none (reach only: the run "
    "ends at convergence, no grasp).",
)
@click.option("--gripper-host", help="Host of the Robotiq URCap server [default: the robot's host].")
@click.option(
    "--gripper-port",
    default=RobotiqConfig.port,
    show_default=True,
    type=click.IntRange(1, 65535),
    help="TCP port of the Robotiq URCap server.",
)
@click.option("--control", "control_kv", multiple=True, metavar="FIELD=VALUE",
              help="Override a ControlConfig field of the network policy, e.g. --control q_weight=0.1 for an "
              "arm with noisy joint readings (repeatable; numbers only).")
@click.pass_context
def run_cmd(
    ctx, sim, robot, camera, model, precision, mugs, seed, oracle, video, json_path, gui, calibration,
    threads, max_time, gripper_kind, gripper_host, gripper_port, control_kv,
):
    """Run the closed loop: reach the mug the policy follows, open the gripper inside it and lift."""
    from click.core import ParameterSource

    from lyrn_runtime.atomic import atomic_write_text

    if sim == bool(robot):
        raise click.UsageError("choose exactly one of --sim or --robot ur-rtde://HOST")
    flags = {"gripper_kind": "--gripper", "gripper_host": "--gripper-host", "gripper_port": "--gripper-port"}
    given = [f for n, f in flags.items() if ctx.get_parameter_source(n) is not ParameterSource.DEFAULT]
    if sim and given:
        raise click.UsageError(f"{', '.join(given)}: for --robot (the simulator has its own gripper)")
    if gripper_kind == GripperKind.NONE and (gripper_host or "--gripper-port" in given):
        raise click.UsageError("--gripper-host and --gripper-port are for --gripper robotiq")
    control = None
    if control_kv:
        if oracle:
            raise click.UsageError("--control is for the network policy (the oracle keeps its own)")
        try:
            control = ControlConfig(**parse_overrides(control_kv))
        except (TypeError, ValueError) as e:
            raise click.UsageError(f"--control: {e}") from None
    if precision != "fp32":
        if oracle or not model:
            raise click.UsageError("--precision needs --model (the float file whose variant to run)")
        try:
            model = str(precision_variant(model, precision))
        except PrecisionError as e:
            raise click.UsageError(f"--precision: {e}") from None
    if sim:
        d = run_sim(model, mugs, seed, oracle, video, gui, calibration, threads, max_time, control=control)
    else:
        missing = [
            n for n, v in (("--camera", camera), ("--calibration", calibration), ("--model", model)) if not v
        ]
        if missing:
            raise click.UsageError(f"--robot needs {', '.join(missing)}")
        if oracle:
            raise click.UsageError("--oracle needs the simulator's ground truth (use --sim)")
        d = run_robot(robot, camera, calibration, model, threads, max_time, gripper_kind, gripper_host,
                      gripper_port, control=control)
    click.echo(summary_line(d))
    if json_path:
        atomic_write_text(json_path, json.dumps(d, indent=2, default=float) + "\n")
