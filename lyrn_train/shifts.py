"""The public shift suite: closed-loop protocols with the scenes drawn away from the training distribution.

A ``Shift`` (one of ``SHIFTS``, by name) changes a protocol's scenes in up to three ways, all seeded:

- the scene sampler (``SceneConfig`` overrides, ``Shift.scene``): colours, light, the rendering camera's
  pose error, where the mugs stand;
- objects added to every scene after its reset (``ShiftedScene``, through ``SimScene.add_object``): the
  look-alikes, which are never targets (not in ``mug_goals()``);
- the episode (``ShiftPerturbation.wrap``, the ``perturb`` protocol of ``Evaluator.run``): an occluder in
  the camera's frames, noise on the joint readings, the no-motion judge of the empty scenes.

``Shift.protocol(PROTOCOLS["table3"])`` gives the shifted protocol: the shift's name in
``ProtocolConfig.shift``, its mug count where it fixes one (``packed`` 4, ``empty`` 0) with the 40 scenes
kept, and its own scene stream (``sampling.PURPOSE_SHIFTS``: disjoint from training, from every other
protocol and from every other shift). The ``Evaluator`` of a shifted protocol builds its scenes with
``Shift.scene_factory`` and wraps every trajectory with ``Shift.perturbation(tr)``; each trajectory's
``shift`` record holds what was drawn (the camera error, the look-alikes, the occluder, the no-motion
judge's figures). ``lyrn evaluate closed-loop --protocol table3 --shift NAME`` runs it.

The shifts (training ranges in ``SceneConfig``'s defaults):

- ``colour``: dark mugs, HSV value 0.08-0.3 and any saturation (training: value 0.35-1, saturation 0-0.9).
- ``lookalikes``: 1-3 objects of mug size in the mugs' colour beside the mugs (solid and hollow cylinders,
  cans, bowls, boxes, some with a handle-like part; never a hollow cylinder with a handle, which is a mug).
- ``light``: grazing (direction z 0.15-0.45 against 0.6-1.5), tinted (each channel 0.55-0.8 against
  0.85-1), dim ambient (0.12-0.3 against 0.35-0.7) and strong diffuse (0.75-1 against 0.3-0.7) and
  specular (0.35-0.6 against 0-0.3) light.
- ``camera-error``: the camera the frames are rendered from is turned by 1.5 deg about a random axis
  through its centre and moved by 1 cm in a random direction from the calibration the runtime reads (the
  crop and everything the policy knows); no jitter on top, so the error is exactly that.
- ``occlusion``: a rectangle of random colour and aspect covering 10-25 % of the crop for the whole reach,
  placed so that it covers at most half of any mug's projected box at the start (a mug hidden entirely
  cannot be reached by any policy).
- ``far``: every mug centre within 3 cm of the workspace's boundary.
- ``packed``: 4 mugs, each after the first 0.8-2 cm (body to body) from another one.
- ``joint-noise``: every joint reading (``getActualQ``) with independent Gaussian noise of 0.02 rad
  standard deviation per joint, drawn anew per reading; the arm itself and the judge see the true joints.
- ``empty``: no mug. Success is that the arm does not move (``lyrn_runtime.sim.judge.judge_no_motion``:
  after 0.2 s no command above 0.05 rad/s and every frame ``no_target``); table3 only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from lyrn_runtime.preprocess import CropResize
from lyrn_runtime.sim.distractors import LookalikeConfig, in_crop, place_lookalikes
from lyrn_runtime.sim.judge import NoMotionConfig, judge_no_motion
from lyrn_runtime.sim.scene import SceneConfig, SimScene
from lyrn_train.degrade import occluder_box
from lyrn_train.evaluator import Episode
from lyrn_train.labels import mug_box_input
from lyrn_train.protocols import ProtocolConfig, Trajectory
from lyrn_train.sampling import PURPOSE_SHIFTS

_LOOKALIKE_TAG = 41  # a scene's look-alikes: default_rng([scene seed, tag])
_OCCLUSION_TAG = 43  # a trajectory's occluder: default_rng([scene seed, start, tag])


@dataclass(frozen=True)
class Shift:
    """One distribution shift (module doc): its name, a one-line description and its parameters."""

    name: str
    description: str
    scene: tuple = ()  # SceneConfig overrides, ((field, value), ...)
    mug_count: int | None = None  # every scene's mug count (None: the protocol's counts)
    lookalikes: tuple = (0, 0)  # look-alikes per scene, inclusive range
    lookalike_distance: tuple = LookalikeConfig.distance  # m, centre to centre from the mug it stands beside
    lookalike_scale: tuple = LookalikeConfig.scale  # of the kind's mug-size radius and height
    lookalike_clearance: float = LookalikeConfig.clearance  # m, from the mugs, the distractors, each other
    occlusion: tuple = (0.0, 0.0)  # fraction of the crop covered by the occluder (0: no occluder)
    occlusion_max_cover: float = 0.5  # largest fraction of a mug's projected box it may cover at the start
    no_motion: NoMotionConfig | None = None  # the judge of a scene without a mug (empty)
    joint_noise: float = 0.0  # rad, std of the Gaussian noise on each joint of each reading (0: none)

    def __post_init__(self):
        if self.name not in PURPOSE_SHIFTS:
            raise ValueError(f"shift name must be one of {sorted(PURPOSE_SHIFTS)}, got {self.name!r}")
        self.scene_config()  # validates the overrides
        self.lookalike_config()  # validates the look-alike parameters
        lo, hi = self.occlusion
        if not (0.0 <= lo <= hi <= 0.5):
            raise ValueError(f"occlusion must be (low, high) with 0 <= low <= high <= 0.5, got {(lo, hi)}")
        if not 0.0 <= self.joint_noise <= 0.1:
            raise ValueError(f"joint_noise must be in [0, 0.1] rad, got {self.joint_noise!r}")
        if (self.mug_count == 0) != (self.no_motion is not None):
            raise ValueError("a shift without mugs is judged by no_motion, and only such a shift")

    def scene_config(self) -> SceneConfig:
        """The scene sampler of the shift: ``SceneConfig`` with the overrides."""
        return SceneConfig(**dict(self.scene))

    def lookalike_config(self) -> LookalikeConfig:
        """The shift's look-alikes (``lyrn_runtime.sim.distractors.place_lookalikes``)."""
        return LookalikeConfig(count=self.lookalikes, distance=self.lookalike_distance,
                               scale=self.lookalike_scale, clearance=self.lookalike_clearance)

    def scene_factory(self) -> SimScene:
        """A fresh simulator for the shift (``Evaluator(scene_factory=...)``)."""
        return ShiftedScene(self)

    def protocol(self, base: ProtocolConfig) -> ProtocolConfig:
        """``base`` (a protocol shape of ``PURPOSE_SHIFTS[name]``) under the shift: same scene count and
        starts, the shift's mug count where it fixes one, its scene stream (``ProtocolConfig.purpose``)."""
        if base.shift is not None:
            raise ValueError(f"protocol {base.name!r} is already shifted ({base.shift})")
        if self.mug_count is None:
            return replace(base, shift=self.name)
        n_scenes = base.scenes_per_count * len(base.mug_counts)
        return replace(base, shift=self.name, mug_counts=(self.mug_count,), scenes_per_count=n_scenes)

    def perturbation(self, tr: Trajectory) -> ShiftPerturbation:
        """The ``perturb`` object of ``Evaluator.run`` for trajectory ``tr`` under the shift."""
        return ShiftPerturbation(self, np.random.default_rng([tr.scene_seed, tr.start, _OCCLUSION_TAG]))

    def record(self) -> dict:
        """JSON-ready: name, description, parameters and the scene streams' purposes."""
        d = asdict(self)
        d["scene"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.scene}
        d["purposes"] = dict(PURPOSE_SHIFTS[self.name])
        return d


SHIFTS: dict[str, Shift] = {
    s.name: s
    for s in (
        Shift("colour", "dark mugs: HSV value 0.08-0.3, saturation 0-1",
              scene=(("mug_value", (0.08, 0.3)), ("mug_saturation", (0.0, 1.0)))),
        Shift("lookalikes", "1-3 mug-size, mug-colour objects beside the mugs", lookalikes=(1, 3)),
        Shift("light", "grazing, tinted, dim-ambient light",
              scene=(("light_dir_z", (0.15, 0.45)), ("light_color", (0.55, 0.8)),
                     ("light_ambient", (0.12, 0.3)), ("light_diffuse", (0.75, 1.0)),
                     ("light_specular", (0.35, 0.6)))),
        Shift("camera-error", "rendering camera 1.5 deg and 1 cm off the calibration",
              scene=(("camera_offset_rot", float(np.radians(1.5))), ("camera_offset_pos", 0.01),
                     ("randomize_camera", False))),
        Shift("occlusion", "an occluder over 10-25 % of the crop", occlusion=(0.10, 0.25)),
        Shift("far", "mug centres within 3 cm of the workspace boundary", scene=(("mug_edge_band", 0.03),)),
        Shift("packed", "4 mugs 0.8-2 cm apart", mug_count=4, scene=(("mug_max_gap", 0.02),)),
        Shift("joint-noise", "joint readings with Gaussian noise, 0.02 rad std per joint", joint_noise=0.02),
        Shift("empty", "no mug: success = no motion", mug_count=0, no_motion=NoMotionConfig()),
    )
}


def get_shift(name: str) -> Shift:
    """The shift called ``name`` (``SHIFTS``)."""
    if name not in SHIFTS:
        raise ValueError(f"unknown shift {name!r}; choose from {sorted(SHIFTS)}")
    return SHIFTS[name]


def shifted_protocol(protocol: str, shift: str) -> ProtocolConfig:
    """``closed_loop.PROTOCOLS[protocol]`` under ``shift``."""
    from lyrn_train.closed_loop import PROTOCOLS

    return get_shift(shift).protocol(PROTOCOLS[protocol])


# --- the scene -------------------------------------------------------------------------------------
class ShiftedScene(SimScene):
    """A ``SimScene`` with the shift's ``SceneConfig`` whose ``reset`` adds the shift's look-alikes
    (``place_lookalikes``); ``lookalikes`` lists their handles."""

    def __init__(self, shift: Shift, **kw):
        self.shift, self.lookalikes = shift, []
        super().__init__(config=shift.scene_config(), **kw)

    def reset(self, seed: int, n_mugs: int | None = None, n_clutter: int | None = None) -> None:
        super().reset(seed, n_mugs=n_mugs, n_clutter=n_clutter)
        rng = np.random.default_rng([int(seed), _LOOKALIKE_TAG])
        self.lookalikes = place_lookalikes(self, self.shift.lookalike_config(), rng)


# --- the episode -----------------------------------------------------------------------------------
class OccludedCamera:
    """The camera with a rectangle painted over the crop in every frame: ``box = (u0, v0, u1, v1)`` in
    fractions of the crop, ``color`` BGR. Only the crop is touched, so a crop-only frame keeps its
    frame-counter border (``lyrn_runtime.sim.camera.SimCamera``)."""

    def __init__(self, inner, cr: CropResize, box: tuple, color: tuple):
        self.inner, self.cr, self.box, self.color = inner, cr, box, np.asarray(color, np.uint8)

    def read(self):
        frame, t = self.inner.read()
        if frame is None:
            return frame, t
        H, W = frame.shape[:2]
        x0, y0, w, h = self.cr.crop_at_scale(W, H)
        u0, v0, u1, v1 = self.box
        out = frame.copy()
        rows = slice(y0 + int(round(v0 * h)), y0 + int(round(v1 * h)))
        out[rows, x0 + int(round(u0 * w)): x0 + int(round(u1 * w))] = self.color
        return out, t

    def __getattr__(self, name):
        return getattr(self.inner, name)


def draw_occluder(scene, shift: Shift, rng: np.random.Generator) -> dict:
    """An occluder for the scene as it stands: area ``shift.occlusion`` of the crop (drawn), aspect 0.5-2,
    uniform position inside the crop, covering at most ``occlusion_max_cover`` of any mug's projected box
    (200 draws; then the draw covering least). Returns ``box`` (fractions of the crop), ``area``,
    ``color`` (BGR) and ``mug_cover`` (largest fraction of a mug box covered)."""
    cal = scene.camera.calib
    cr = CropResize(cal.crop, cal.image_size, 128)
    mugs = [mug_box_input(cal.K, cal.T_base_cam, T, cr) / cr.input_size for T in scene.mug_poses()]
    best = occluder_box(rng, shift.occlusion, mugs, shift.occlusion_max_cover)
    color = tuple(int(c) for c in rng.integers(0, 256, 3))
    return {"box": list(best[0]), "area": best[2], "color": list(color), "mug_cover": float(best[1])}


class NoisyJoints:
    """The receive interface with independent Gaussian noise of ``std`` rad on each joint of every
    ``getActualQ`` reading, drawn from ``rng``; every other reading passes through."""

    def __init__(self, inner, rng: np.random.Generator, std: float):
        self._inner, self.rng, self.std = inner, rng, float(std)
        self.readings = 0

    def getActualQ(self):
        self.readings += 1
        q = np.asarray(self._inner.getActualQ(), float)
        return [float(v) for v in q + self.rng.normal(0.0, self.std, q.shape)]

    def __getattr__(self, name):
        return getattr(self._inner, name)


class CommandLog:
    """The control interface, recording ``(t, qd)`` of every speedJ, t in s of robot time from ``t0``."""

    def __init__(self, inner, receive, t0: float):
        self._inner, self._receive, self.t0, self.commands = inner, receive, t0, []

    def speedJ(self, qd, acceleration=0.5, time=0.0):
        self.commands.append((float(self._receive.getTimestamp()) - self.t0, np.asarray(qd, float).copy()))
        return self._inner.speedJ(qd, acceleration, time)

    def __getattr__(self, name):
        return getattr(self._inner, name)


@dataclass
class ShiftPerturbation:
    """The shift's ``perturb`` object for one trajectory: ``wrap`` puts the occluder before the camera, the
    joint noise behind the receive interface and, for a scene without a mug, the command log before the
    control and the no-motion judge in place of the grasp judge; ``result`` returns what the scene and the
    episode drew (``TrajectoryResult.shift``)."""

    shift: Shift
    rng: np.random.Generator
    state: dict = field(default_factory=dict)

    def wrap(self, ep: Episode) -> Episode:
        s, scene = self.shift, ep.scene
        changes = {}
        if s.occlusion[1] > 0:
            occ = draw_occluder(scene, s, self.rng)
            cal = scene.camera.calib
            changes["camera"] = OccludedCamera(ep.camera, CropResize(cal.crop, cal.image_size, 128),
                                               tuple(occ["box"]), tuple(occ["color"]))
            self.state["occluder"] = occ
        if s.joint_noise > 0:
            changes["receive"] = NoisyJoints(ep.receive, self.rng, s.joint_noise)
            self.state["joint_noise_rad"] = s.joint_noise
        if s.no_motion is not None:
            log = CommandLog(ep.control, ep.receive, float(ep.receive.getTimestamp()))
            changes["control"] = log
            changes["judge"] = lambda res: judge_no_motion(res, log.commands, s.no_motion)
        return replace(ep, **changes)

    def result(self, res, ep: Episode) -> dict:
        scene = ep.scene
        out = {"name": self.shift.name, **self.state}
        cal, cam = scene.camera.calib, scene.camera
        if cam.T_base_cam is not None:
            T0, T1 = np.asarray(cal.T_base_cam), np.asarray(cam.T_base_cam)
            c = np.clip((np.trace(T0[:3, :3].T @ T1[:3, :3]) - 1) / 2, -1.0, 1.0)
            out["camera_error"] = {"rot_deg": float(np.degrees(np.arccos(c))),
                                   "pos_m": float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))}
        objects = getattr(scene, "lookalikes", [])
        if objects:
            out["lookalikes"] = [{"kind": o.kind, "handle": o.handle, "size_m": list(o.size)}
                                 for o in (scene.objects[h] for h in objects if h in scene.objects)]
        L = cam.lighting
        out["light"] = {"direction": [float(v) for v in L.direction], "color": [float(v) for v in L.color],
                        "ambient": float(L.ambient), "diffuse": float(L.diffuse),
                        "specular": float(L.specular)}
        out["mug_rgba"] = list(scene.mug_colors()[0]) if scene.active_mugs else None
        return out


__all__ = ["SHIFTS", "CommandLog", "NoisyJoints", "OccludedCamera", "Shift", "ShiftPerturbation",
           "ShiftedScene", "draw_occluder", "get_shift", "in_crop", "place_lookalikes", "shifted_protocol"]
