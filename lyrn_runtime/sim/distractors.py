"""Objects on the table that are not mugs: the procedural look-alike family and where it may stand.

One family serves the evaluation's ``lookalikes`` shift (``lyrn_train.shifts``) and the training scenes
(``lyrn_train.datagen``); each draws from a seed stream of its own, so the two never share a scene.

- ``object_parts(kind, radius, height, handle)``: the boxes and cylinders of a kind (``OBJECT_KINDS``), the
  shapes ``SimScene.add_object`` builds; ``default_object_size(kind)`` its mug-size ``(radius, height)``.
- ``LookalikeConfig`` and ``place_lookalikes(scene, cfg, rng)``: a drawn number of look-alikes of random kind
  and mug-like size in the mugs' colour, each beside a random mug, inside the crop and clear of the mugs,
  the distractors and the robot base. They are added objects, so never targets (not in ``mug_goals()``).
- ``mug_footprint``, ``distractor_boxes``, ``in_crop``: the footprints and the view test they use (shared with
  the closed-loop protocols).

No pybullet import here: the functions work through the scene's client (``scene.p``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyrn_runtime.objects import MUG

#: kinds of ``SimScene.add_object``: objects of mug size that are not mugs (``object_parts``)
OBJECT_KINDS = ("cylinder", "tube", "can", "bowl", "box")
#: kinds that may carry a handle-like part (never a hollow cylinder: with a handle it is a mug)
HANDLE_KINDS = ("cylinder", "can", "box")
ROBOT_CLEARANCE = 0.22  # m, look-alikes keep this plus their radius from the robot base (as the clutter)


def default_object_size(kind: str) -> tuple[float, float]:
    """``(radius, height)`` m of a kind at mug size: the mug's outer radius and height, a narrower taller
    can, a wider lower bowl (a box's radius is its half width)."""
    if kind not in OBJECT_KINDS:
        raise ValueError(f"object kind must be one of {OBJECT_KINDS}, got {kind!r}")
    ro, h = MUG.outer_radius, MUG.height
    return {"cylinder": (ro, h), "tube": (ro, h), "can": (0.75 * ro, 1.2 * h), "bowl": (1.4 * ro, 0.55 * h),
            "box": (0.9 * ro, h)}[kind]


def object_parts(kind: str, radius: float, height: float, handle: bool = False) -> list[tuple]:
    """Boxes and cylinders ``(kind, dims, position (3,), quaternion (4,))`` of an added object in its frame
    (centre of the bottom face, z up), the convention of ``mug.mug_parts``: ``cylinder`` and ``box`` are
    solid, ``can`` a cylinder with a rim, ``tube`` an open hollow cylinder (a glass), ``bowl`` a hollow
    cone opening upwards; ``handle`` adds a mug-like handle of three boxes along +x."""
    if kind not in OBJECT_KINDS:
        raise ValueError(f"object kind must be one of {OBJECT_KINDS}, got {kind!r}")
    if not (0.005 <= radius <= 0.15 and 0.005 <= height <= 0.3):
        raise ValueError(f"object size must be radius in [0.005, 0.15] m, height in [0.005, 0.3] m, "
                         f"got {(radius, height)}")
    q0 = (0.0, 0.0, 0.0, 1.0)
    if kind == "cylinder":
        parts = [("cyl", (radius, height), (0.0, 0.0, height / 2), q0)]
    elif kind == "box":
        parts = [("box", (radius, radius, height / 2), (0.0, 0.0, height / 2), q0)]
    elif kind == "can":
        rim = min(0.006, height / 10)
        parts = [("cyl", (0.93 * radius, height - rim), (0.0, 0.0, (height - rim) / 2), q0),
                 ("cyl", (radius, rim), (0.0, 0.0, height - rim / 2), q0)]
    else:  # hollow: a floor and 12 wall boxes, vertical (tube) or leaning out by 25 deg (bowl)
        wall, floor, n = MUG.wall, MUG.bottom, 12
        tilt = np.radians(25.0) if kind == "bowl" else 0.0
        r0 = radius - (height - floor) * np.tan(tilt) if kind == "bowl" else radius
        r0 = max(r0, 0.3 * radius)
        parts = [("cyl", (r0, floor), (0.0, 0.0, floor / 2), q0)]
        length = (height - floor) / np.cos(tilt)
        seg = 2.0 * radius * np.tan(np.pi / n)
        for i in range(n):
            a = 2 * np.pi * (i + 0.5) / n
            rc = r0 - wall / 2 + (length / 2) * np.sin(tilt)
            pos = (rc * np.cos(a), rc * np.sin(a), floor + (length / 2) * np.cos(tilt))
            qa = np.array([0.0, 0.0, np.sin(a / 2), np.cos(a / 2)])
            qt = np.array([0.0, np.sin(tilt / 2), 0.0, np.cos(tilt / 2)])
            parts.append(("box", (wall / 2, seg / 2, length / 2), pos, tuple(_quat_mul(qa, qt))))
    if handle:
        w, (z0, z1), reach = MUG.handle_width, MUG.handle_z, MUG.handle_reach
        z0, z1 = z0 * height / MUG.height, z1 * height / MUG.height
        parts += [("box", (reach / 2 + 0.002, w / 2, w / 2), (radius + reach / 2 - 0.002, 0, z1 - w / 2), q0),
                  ("box", (reach / 2 + 0.002, w / 2, w / 2), (radius + reach / 2 - 0.002, 0, z0 + w / 2), q0),
                  ("box", (w / 2, w / 2, (z1 - z0) / 2), (radius + reach - w / 2, 0, (z0 + z1) / 2), q0)]
    return parts


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions ``(x, y, z, w)``."""
    (ax, ay, az, aw), (bx, by, bz, bw) = a, b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


# --- footprints and the view ---------------------------------------------------------------------------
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


def in_crop(scene, X_base: np.ndarray, margin: float = 0.05) -> bool:
    """Whether the base-frame point projects (through the calibration) inside the crop, ``margin`` of the
    crop's size from its edges."""
    cal = scene.camera.calib
    u, v = cal.project(np.asarray(X_base, float)[None])[0]
    x0, y0, w, h = cal.crop
    return x0 + margin * w <= u <= x0 + (1 - margin) * w and y0 + margin * h <= v <= y0 + (1 - margin) * h


# --- look-alikes ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LookalikeConfig:
    """How many look-alikes a scene gets and where they stand (m)."""

    count: tuple = (1, 3)  # look-alikes per scene, inclusive range
    distance: tuple = (0.10, 0.17)  # m, centre to centre from the mug a look-alike stands beside
    scale: tuple = (0.9, 1.1)  # of the kind's mug-size radius and height (each drawn on its own)
    clearance: float = 0.01  # m, from the mugs' footprints, the distractors and each other
    # probability that a look-alike stands beside a mug; otherwise anywhere in the mug workspace (where a
    # mug could stand). A scene without a mug places every look-alike anywhere (unless this is 1: none)
    beside_prob: float = 1.0
    # m; > 0 rounds radius and height to multiples of it, which bounds the distinct shapes a long run
    # creates (PyBullet keeps one compound per kind, size and handle for the client's life); 0: continuous
    size_step: float = 0.0
    # look-alikes never drawn, by ``lookalike_name`` ("tube", "cylinder+handle", ...): a draw that gives one
    # is drawn again on the same stream. A bare mug-coloured tube or cylinder is, from one view, the image of
    # a mug with its handle turned away, so a presence head taught to reject them rejects such mugs too
    exclude: tuple = ()

    def __post_init__(self):
        lo, hi = self.count
        if not (0 <= lo <= hi <= 6):
            raise ValueError(f"look-alike count must be (low, high) with 0 <= low <= high <= 6, "
                             f"got {(lo, hi)}")
        lo, hi = self.distance
        if not (0.0 < lo <= hi <= 0.5):
            raise ValueError(f"look-alike distance must be (low, high) m with 0 < low <= high <= 0.5, "
                             f"got {(lo, hi)}")
        lo, hi = self.scale
        if not (0.3 <= lo <= hi <= 2.0):
            raise ValueError(f"look-alike scale must be (low, high) with 0.3 <= low <= high <= 2, "
                             f"got {(lo, hi)}")
        if not (0.0 <= self.clearance <= 0.1):
            raise ValueError(f"look-alike clearance must be in [0, 0.1] m, got {self.clearance}")
        if not (0.0 <= self.beside_prob <= 1.0):
            raise ValueError(f"look-alike beside_prob must be in [0, 1], got {self.beside_prob}")
        if not (0.0 <= self.size_step <= 0.01):
            raise ValueError(f"look-alike size_step must be in [0, 0.01] m, got {self.size_step}")
        object.__setattr__(self, "exclude", tuple(str(n) for n in self.exclude))
        unknown = sorted(set(self.exclude) - set(LOOKALIKE_NAMES))
        if unknown:
            raise ValueError(f"look-alike exclude: unknown {unknown}; names are {list(LOOKALIKE_NAMES)}")
        if set(LOOKALIKE_NAMES) <= set(self.exclude):
            raise ValueError("look-alike exclude leaves no look-alike to draw")


def lookalike_name(kind: str, handle: bool) -> str:
    """``"kind"`` or ``"kind+handle"``: a look-alike's name in ``LookalikeConfig.exclude``."""
    return f"{kind}+handle" if handle else kind


#: every look-alike ``place_lookalikes`` can draw
LOOKALIKE_NAMES = tuple(lookalike_name(k, h) for k in OBJECT_KINDS for h in (False, True)
                        if not h or k in HANDLE_KINDS)


def place_lookalikes(scene, cfg: LookalikeConfig, rng: np.random.Generator) -> list[int]:
    """Add look-alikes (a count drawn from ``cfg.count``) to ``scene``: each of a random kind and a mug-size
    scale in the colour of the scene's mugs, beside a random mug (``cfg.distance`` from its centre) or, with
    probability ``1 - cfg.beside_prob``, anywhere in the mug workspace; inside the crop, ``cfg.clearance``
    from the mugs, the distractors and the robot base. A look-alike with no free place in 200 draws is left
    out. Returns the handles."""
    lo, hi = cfg.count
    poses = scene.mug_poses()
    if hi == 0 or (not poses and cfg.beside_prob >= 1.0):
        return []
    mugs = [d for T in poses for d in mug_footprint(T)]
    handles = []
    for _ in range(int(rng.integers(lo, hi + 1))):
        while True:  # LookalikeConfig.exclude: draw again (with none excluded, one draw: the same stream)
            kind = OBJECT_KINDS[int(rng.integers(len(OBJECT_KINDS)))]
            handle = kind in HANDLE_KINDS and bool(rng.random() < 0.5)
            if lookalike_name(kind, handle) not in cfg.exclude:
                break
        r, h = (v * rng.uniform(*cfg.scale) for v in default_object_size(kind))
        if cfg.size_step > 0:
            r, h = (max(cfg.size_step, cfg.size_step * round(v / cfg.size_step)) for v in (r, h))
        reach = r + (MUG.handle_reach if handle else 0.0)
        beside = bool(poses) and (cfg.beside_prob >= 1.0 or bool(rng.random() < cfg.beside_prob))
        k = int(rng.integers(len(poses))) if beside else None
        boxes = distractor_boxes(scene)
        for _ in range(200):
            if beside:
                a, d = rng.uniform(-np.pi, np.pi), rng.uniform(*cfg.distance)
                xy = poses[k][:2, 3] + d * np.array([np.cos(a), np.sin(a)])
            else:
                ws = scene.config
                xy = np.array([rng.uniform(*ws.workspace_x), rng.uniform(*ws.workspace_y)])
            yaw = rng.uniform(-np.pi, np.pi)
            if _lookalike_clear(scene, xy, reach, h, mugs, boxes, cfg.clearance):
                T = np.eye(4)
                T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
                T[:3, 3] = [xy[0], xy[1], scene.calib.table_height]
                handles.append(scene.add_object(kind, T, (r, h), scene.mug_color(), handle))
                break
    return handles


def lookalike_corners(scene, handle: int) -> np.ndarray:
    """The 8 corners (8, 3), base frame, of an added object's 3D bounding box where it stands now (handle
    included), as ``MugGeometry.bbox_corners`` for a mug."""
    o = scene.objects[handle]
    r, h = o.size
    xs = (-r, r + (MUG.handle_reach if o.handle else 0.0))
    X = np.array([[x, y, z] for x in xs for y in (-r, r) for z in (0.0, h)])
    T = scene.object_pose(handle)
    return X @ T[:3, :3].T + T[:3, 3]


def _lookalike_clear(scene, xy, reach, height, mugs, boxes, clearance) -> bool:
    if np.linalg.norm(xy) < ROBOT_CLEARANCE + reach:
        return False
    if not in_crop(scene, [xy[0], xy[1], scene.calib.table_height + height / 2]):
        return False
    if any(np.linalg.norm(xy - c) < reach + rc + clearance for c, rc in mugs):
        return False
    return all(np.linalg.norm(np.maximum(np.maximum(lo - xy, xy - hi), 0.0)) >= reach + clearance
               for lo, hi in boxes)


__all__ = ["HANDLE_KINDS", "OBJECT_KINDS", "ROBOT_CLEARANCE", "LookalikeConfig", "default_object_size",
           "distractor_boxes", "in_crop", "lookalike_corners", "mug_footprint", "object_parts",
           "place_lookalikes"]
