"""Frame-level check of "no motion without a mug": the share of policy steps that report ``no_target`` on
frames with no mug in them (``lyrn evaluate frames``).

Four kinds of stream, each ``steps`` frames long, fed to a fresh ``Policy.step`` loop at the nominal
period with the arm's q held: ``noise`` (uniform random pixels, a new frame each step), ``black``,
``mugless`` (simulator frames of scenes from the evaluation's own seed stream with every mug moved out of
view: the table, the clutter and the arm remain) and ``lookalikes`` (the same scenes with 1-3 look-alikes,
``LookalikeConfig``'s defaults, placed beside the mugs before the mugs are moved away: mug-shaped objects
in the mugs' colour, and no mug). Per kind: the share of steps that are ``no_target`` and
the share of streams whose command ever exceeded ``MOVE_SPEED`` (rad/s). Black frames meet the runtime's
blank-frame rule (``ControlConfig.blank_std``) before the network; ``--control blank_std=0`` shows what
the network makes of them.
"""

from __future__ import annotations

import json

import click
import numpy as np

from lyrn_runtime.atomic import atomic_write_text
from lyrn_runtime.control import ControlConfig
from lyrn_runtime.policy import BLANK_REASON, Policy, Status
from lyrn_train.sampling import PURPOSE_FAULTS, scene_seed

KINDS = ("noise", "black", "mugless", "lookalikes")
MOVE_SPEED = 0.05  # rad/s: a stream "moved" when any |qd_i| exceeded this


_LOOKALIKE_TAG = 11  # the look-alikes' stream of stream k: default_rng([seed, k, _LOOKALIKE_TAG])


def _mugless_scene(seed: int, k: int, lookalikes: bool = False):
    """A simulator frame source: a scene with its mugs moved 5 m away, the arm at a random start; with
    ``lookalikes``, 1-3 look-alikes placed beside the mugs first. Returns ``(scene, look-alike handles)``."""
    from lyrn_runtime.sim.distractors import LookalikeConfig, place_lookalikes
    from lyrn_runtime.sim.oracle import random_start
    from lyrn_runtime.sim.scene import SimScene

    scene = SimScene()
    scene.reset(scene_seed(seed, k, PURPOSE_FAULTS), n_mugs=1 + k % 4)
    random_start(scene, np.random.default_rng([seed, k, 7]), 0.35)
    handles = (place_lookalikes(scene, LookalikeConfig(), np.random.default_rng([seed, k, _LOOKALIKE_TAG]))
               if lookalikes else [])
    for i, T in enumerate(scene.mug_poses()):
        T = T.copy()
        T[0, 3] += 5.0 + i
        scene.move_mug(i, T)
    return scene, handles


def check_frames(model: str, streams: int = 20, steps: int = 25, control: ControlConfig | None = None,
                 seed: int = 2027, scale: float = 0.25) -> dict:
    """Run ``streams`` streams of each kind; returns per-kind shares (see the module doc)."""
    policy = Policy.load(model, threads=1, control=control)
    W, H = policy.meta.full_size
    shape = (int(round(H * scale)), int(round(W * scale)), 3)
    rng = np.random.default_rng(seed)
    out = {}
    with click.progressbar(length=streams * len(KINDS), label="frames") as bar:
        for kind in KINDS:
            no_target = blank = moved = total = placed = 0
            for k in range(streams):
                scene = None
                if kind in ("mugless", "lookalikes"):
                    scene, handles = _mugless_scene(seed, k, kind == "lookalikes")
                    placed += len(handles)
                q = scene.get_q() if scene is not None else np.array([0.0, -1.4, 1.6, -1.8, -1.57, 0.0])
                policy.reset()
                fast = False
                for _ in range(steps):
                    if kind == "noise":
                        frame = rng.integers(0, 256, shape, dtype=np.uint8)
                    elif kind == "black":
                        frame = np.zeros(shape, np.uint8)
                    else:
                        frame = scene.camera.render(scale)
                    cmd = policy.step(frame, q)
                    no_target += cmd.status == Status.NO_TARGET
                    blank += cmd.reason.startswith(BLANK_REASON)
                    fast |= float(np.max(np.abs(cmd.qd))) > MOVE_SPEED
                    total += 1
                moved += fast
                if scene is not None:
                    scene.close()
                bar.update(1)
            out[kind] = {"streams": streams, "steps": total, "no_target_percent": 100.0 * no_target / total,
                         "blank_percent": 100.0 * blank / total,
                         "moved_percent": 100.0 * moved / streams}
            if kind == "lookalikes":  # a look-alike with no free place is left out (place_lookalikes)
                out[kind]["lookalikes_placed"] = placed
    return out


@click.command("frames")
@click.option("--model", type=click.Path(exists=True, dir_okay=False), required=True, help="ONNX model.")
@click.option("--streams", type=click.IntRange(1, 10000), default=20, show_default=True,
              help="Streams per kind (noise, black, mug-less simulator frames, look-alikes without a mug).")
@click.option("--steps", type=click.IntRange(1, 1000), default=25, show_default=True,
              help="Policy steps per stream (50 Hz).")
@click.option("--control", "control_kv", multiple=True, metavar="FIELD=VALUE",
              help="Override a ControlConfig field, e.g. --control evidence_cells=3 (repeatable).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the shares here.")
def frames_cmd(model, streams, steps, control_kv, json_path):
    """Share of no_target steps, and of streams that moved, on frames without a mug."""
    from lyrn_train.closed_loop import parse_control_overrides

    control = ControlConfig(**parse_control_overrides(control_kv))
    out = {"model": model, "control_overrides": parse_control_overrides(control_kv),
           "kinds": check_frames(model, streams, steps, control)}
    for kind, r in out["kinds"].items():
        click.echo(f"{kind:10s} no_target {r['no_target_percent']:5.1f} % of {r['steps']} steps, "
                   f"moved (> {MOVE_SPEED} rad/s) in {r['moved_percent']:5.1f} % of {r['streams']} streams, "
                   f"blank-frame rule {r['blank_percent']:5.1f} %")
    if json_path:
        atomic_write_text(json_path, json.dumps(out, indent=2) + "\n")
