"""The pose baseline's accuracy measures (Tekin et al., paper V-A): ADD-S (Hinterstoisser et al.) over
points on the mug's surface, and the table-plane translation error of the paper's Table II.

ADD-S is the mean, over the model points placed by the true pose, of the distance to the closest model
point placed by the estimate: a turn that maps the model onto itself costs nothing, so the body's yaw
is free and only the handle's place counts. Its floor for such a turn is set by the sampling, not 0:
about 1.5 mm at ``mug_model_points``' default 2000 points (3.6 mm with the handle turned half a turn).

Frames: ``T_*_mug`` (4, 4) mug frame (origin at the bottom face's centre, z up, handle along +x) in the
UR5 base frame; points (N, 3) in the mug frame; metres.
"""

from __future__ import annotations

import numpy as np

from lyrn_runtime.objects import MUG, MugGeometry

ADD_S_THRESHOLD = 0.1  # correct below this fraction of the object's diameter (Hinterstoisser et al.)
PAPER_THRESHOLD_M = 0.012  # m, the paper's absolute ADD-S threshold: 10 % of its mug's diameter
TRANSLATION_THRESHOLD_M = 0.03  # m, the paper's Table II: correct within 3 cm in the table plane


def _cylinder(r: float, z0: float, z1: float):
    """(area, length along u, length along v, map of (k, 2) in [0, 1)^2 -> (k, 3)) of a wall."""

    def f(uv):
        a = 2 * np.pi * uv[:, 0]
        return np.stack([r * np.cos(a), r * np.sin(a), z0 + (z1 - z0) * uv[:, 1]], -1)

    return 2 * np.pi * r * (z1 - z0), 2 * np.pi * r, z1 - z0, f


def _annulus(r0: float, r1: float, z: float):
    """The same for a horizontal ring (a disc when ``r0 = 0``); v uniform in radius squared: uniform
    in area."""

    def f(uv):
        a, rho = 2 * np.pi * uv[:, 0], np.sqrt(r0**2 + (r1**2 - r0**2) * uv[:, 1])
        return np.stack([rho * np.cos(a), rho * np.sin(a), np.full(len(uv), z)], -1)

    return np.pi * (r1**2 - r0**2), np.pi * (r0 + r1), r1 - r0, f


def _rect(p0, eu, ev):
    """The same for the rectangle ``p0 + u * eu + v * ev`` (``eu``, ``ev`` orthogonal, m)."""
    p0, eu, ev = (np.asarray(v, float) for v in (p0, eu, ev))
    lu, lv = float(np.linalg.norm(eu)), float(np.linalg.norm(ev))
    return lu * lv, lu, lv, lambda uv: p0 + uv[:, :1] * eu + uv[:, 1:] * ev


def _handle_faces(mug: MugGeometry) -> list:
    """The handle's visible faces: a C of square section ``handle_width`` in the x-z plane (two bars
    from the outer wall out to ``handle_reach``, joined by an upright at the far end; ``sim.mug``'s
    three boxes), without the faces against the wall."""
    w, (z0, z1), ro = mug.handle_width, mug.handle_z, mug.outer_radius
    x1, hw, reach = ro + mug.handle_reach, w / 2, mug.handle_reach
    ex, ey, ez = np.eye(3)
    faces = []
    for y in (-hw, hw):  # the two flat sides: top bar, bottom bar, upright
        faces += [_rect((ro, y, z1 - w), reach * ex, w * ez), _rect((ro, y, z0), reach * ex, w * ez),
                  _rect((x1 - w, y, z0 + w), w * ex, (z1 - z0 - 2 * w) * ez)]
    for p0, eu in (((ro, -hw, z1), reach * ex), ((ro, -hw, z0), reach * ex), ((x1, -hw, z0), (z1 - z0) * ez),
                   ((ro, -hw, z1 - w), (reach - w) * ex), ((ro, -hw, z0 + w), (reach - w) * ex),
                   ((x1 - w, -hw, z0 + w), (z1 - z0 - 2 * w) * ez)):  # outer and inner strips, w across
        faces.append(_rect(p0, eu, w * ey))
    return faces


def mug_model_points(mug: MugGeometry = MUG, n: int = 2000, seed: int = 0, handle: bool = True) -> np.ndarray:
    """(about ``n``, 3) m: points on the mug's surface in the mug frame (outer wall, rim, bottom, inner
    wall, cavity floor and, with ``handle``, the handle), about uniform in area: each face gets its share
    of ``n`` as a regular grid of about square cells, shifted by an offset per face drawn from
    ``np.random.default_rng(seed)`` (a regular grid halves ADD-S's sampling floor of a jittered one)."""
    ri, ro, h, b = mug.inner_radius, mug.outer_radius, mug.height, mug.bottom
    faces = [_cylinder(ro, 0.0, h), _annulus(ri, ro, h), _annulus(0.0, ro, 0.0), _cylinder(ri, b, h),
             _annulus(0.0, ri, b)]
    if handle:
        faces += _handle_faces(mug)
    total = sum(f[0] for f in faces)
    rng = np.random.default_rng(seed)
    out = []
    for area, lu, lv, f in faces:
        k = n * area / total
        nu = max(1, int(round(np.sqrt(k * lu / lv))))  # cells about square on the surface
        nv = max(1, int(round(k / nu)))
        grid = np.stack(np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij"), -1).reshape(-1, 2)
        out.append(f((grid + rng.random(2)) / (nu, nv)))
    return np.concatenate(out)


def add_s(T_est: np.ndarray, T_true: np.ndarray, points: np.ndarray, chunk: int = 512) -> float:
    """ADD-S (m): the mean over ``points`` (N, 3, mug frame) placed by ``T_true`` (4, 4) of the distance
    to the closest of ``points`` placed by ``T_est`` (4, 4). Computed in the estimate's mug frame, in
    chunks of ``chunk`` rows of the (N, N) distance matrix."""
    T_est, T_true, P = (np.asarray(v, float) for v in (T_est, T_true, points))
    R = T_est[:3, :3].T @ T_true[:3, :3]  # the true pose in the estimate's mug frame
    t = T_est[:3, :3].T @ (T_true[:3, 3] - T_est[:3, 3])
    A = P @ R.T + t
    p2 = (P**2).sum(1)  # |a - p|^2 = |a|^2 + p2 - 2 a.p: the nearest p minimises p2 - 2 a.p
    rows = range(0, len(A), chunk)
    nearest = np.concatenate([np.argmin(p2 - 2.0 * A[i : i + chunk] @ P.T, 1) for i in rows])
    return float(np.linalg.norm(A - P[nearest], axis=1).mean())  # exact distances to the nearest found


def diameter_threshold_m(mug: MugGeometry = MUG) -> float:
    """m: ``ADD_S_THRESHOLD`` of the body's outer diameter ``2 * outer_radius`` (handle excluded): 9.2 mm
    for ``MUG``."""
    return ADD_S_THRESHOLD * 2.0 * mug.outer_radius


def add_s_correct(
    T_est: np.ndarray, T_true: np.ndarray, points: np.ndarray, threshold_m: float = PAPER_THRESHOLD_M
) -> bool:
    """Whether ``add_s`` is below ``threshold_m`` (m): by default the paper's 12 mm; 10 % of this mug's
    body diameter, ``0.1 * 2 * outer_radius``, is ``diameter_threshold_m()``."""
    return add_s(T_est, T_true, points) < threshold_m


def translation_error_2d(T_est: np.ndarray, T_true: np.ndarray) -> float:
    """m: distance in the base frame's x-y plane between the origins of ``T_est`` and ``T_true`` (4, 4)
    (the paper's Table II, correct within ``TRANSLATION_THRESHOLD_M``)."""
    d = np.asarray(T_est, float)[:2, 3] - np.asarray(T_true, float)[:2, 3]
    return float(np.hypot(d[0], d[1]))
