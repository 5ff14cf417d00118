"""The symmetry-aware control Lyapunov function (cLf) of the LyRN paper and its velocity control.

Paper, section II:
- eq. 1: ``V = 0.5 ||X_H - X_G*||_F^2`` with ``X_G*`` the symmetric copy of the goal whose rotation
  is closest to the end-effector's (``symmetric_goal``);
- ``grad V = proj_se3(X_H^T (X_H - X_G*))`` (``clf_gradient``);
- eq. 2: ``u = -J^-1 vee(grad V)`` (``clf_control``), here with a damped inverse near singularities;
- eq. 5/6: ``V(q + d e_i) - V(q) ~= -d e_i^T J^T Q J u`` with ``Q = diag(2,2,2,1,1,1)``
  (``differential_residual``).

Frames: ``T_base_tcp`` end-effector, ``T_base_goal`` target; the cLf is on the tcp frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lyrn_runtime.kinematics import T_FLANGE_TCP, body_jacobian, fk_and_body_jacobian, forward_kinematics
from lyrn_runtime.se3 import proj_se3, vee

#: Q of eq. 5: ``tr(hat(a)^T hat(b)) = a^T Q b`` for twists ``(omega, v)``.
Q_DIFF = np.diag([2.0, 2.0, 2.0, 1.0, 1.0, 1.0])


@dataclass(frozen=True)
class Symmetry:
    """Symmetries of a target about its own frame.

    ``continuous_z``: invariant to any rotation about the target z axis (a mug).
    ``discrete``: extra 3x3 rotations (in the target frame) that map the object onto itself, e.g. a
    flip ``diag(1, -1, -1)`` (pi about x) for an object symmetric top-to-bottom. The identity is implied.
    """

    continuous_z: bool = True
    discrete: tuple = field(default_factory=tuple)

    def candidates(self) -> list[np.ndarray]:
        return [np.eye(3)] + [np.asarray(R, float) for R in self.discrete]


MUG_SYMMETRY = Symmetry(continuous_z=True)


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def best_z_angle(R_base_tcp: np.ndarray, R_base_g: np.ndarray) -> float:
    """argmin over a of ``||R_H - R_g Rz(a)||_F`` in closed form: maximise ``tr(R_H^T R_g Rz(a))``.

    With ``M = R_g^T R_H``, ``tr(Rz(a)^T M) = cos(a)(M00 + M11) + sin(a)(M10 - M01)``.
    """
    M = R_base_g.T @ R_base_tcp
    return float(np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1]))


def symmetric_goal(
    T_base_tcp: np.ndarray, T_base_goal: np.ndarray, symmetry: Symmetry = MUG_SYMMETRY
) -> np.ndarray:
    """``T_base_goal_star`` (eq. 1): the goal's symmetric copy (same origin) whose rotation is
    Frobenius-closest to the tcp's."""
    R_H = T_base_tcp[:3, :3]
    best, best_cost = None, np.inf
    for R_d in symmetry.candidates():
        R_g = T_base_goal[:3, :3] @ R_d
        if symmetry.continuous_z:
            R_g = R_g @ _rz(best_z_angle(R_H, R_g))
        cost = np.sum((R_H - R_g) ** 2)
        if cost < best_cost:
            best, best_cost = R_g, cost
    T = np.array(T_base_goal, dtype=float)
    T[:3, :3] = best
    return T


def _axis_weights(w_lateral: float, w_axial: float) -> np.ndarray:
    return np.array([w_lateral, w_lateral, w_axial])


def clf_value(
    T_base_tcp: np.ndarray, T_base_goal_star: np.ndarray, w_lateral: float = 1.0, w_axial: float = 1.0
) -> float:
    """``V = 0.5 ||T_H - T_G*||_F^2`` (eq. 1; dimensionless mix of rotation and metres).

    With weights: ``V = 0.5 (||R_H - R_G*||_F^2 + e^T W e)``, ``e = R_G*^T (p_H - p_G)`` the tcp position in
    the goal frame and ``W = diag(w_lateral, w_lateral, w_axial)``; ``W = I`` is the paper's cLf exactly.
    """
    R_H, R_G = T_base_tcp[:3, :3], T_base_goal_star[:3, :3]
    e = R_G.T @ (T_base_tcp[:3, 3] - T_base_goal_star[:3, 3])
    return 0.5 * float(np.sum((R_H - R_G) ** 2) + e @ (_axis_weights(w_lateral, w_axial) * e))


def clf_gradient(
    T_base_tcp: np.ndarray, T_base_goal_star: np.ndarray, w_lateral: float = 1.0, w_axial: float = 1.0
) -> np.ndarray:
    """``grad V = proj_se3(T_H^T (T_H - T_G*))`` (4x4, in se(3), body frame of the tcp); with weights the
    translation column becomes ``R_H^T R_G* W e`` (the same formula at ``W = I``)."""
    R_H, R_G = T_base_tcp[:3, :3], T_base_goal_star[:3, :3]
    e = R_G.T @ (T_base_tcp[:3, 3] - T_base_goal_star[:3, 3])
    M = np.zeros((4, 4))
    M[:3, :3] = R_H.T @ (R_H - R_G)
    M[:3, 3] = R_H.T @ (R_G @ (_axis_weights(w_lateral, w_axial) * e))
    return proj_se3(M)


@dataclass(frozen=True)
class ClfConfig:
    """Singularity handling of ``u = -J^-1 vee(grad V)``.

    Away from singularities (smallest singular value ``s_min`` of J at least ``sigma_threshold``) u is
    exactly eq. 2. Below it, u is the damped least-squares solution in the cLf's own metric Q:
    ``u = -(J^T Q J + lambda^2 I)^-1 J^T Q g`` with
    ``lambda^2 = damping_max * (1 - (s_min / sigma_threshold)^2)``, which equals eq. 2 at lambda = 0
    and keeps ``dV/dt = g^T Q J u <= 0`` for every lambda (a descent direction even at a singularity).
    The result is then scaled so that ``max |u_i| <= u_max`` (rad/s, direction kept). Never NaN,
    never unbounded.

    Weights (see ``clf_value``): with ``u = -J^-1 vee(grad V)`` the tcp position error in the goal frame
    obeys ``de/dt = -W e`` exactly, so each axis decays at its own rate; ``w_lateral > w_axial`` aligns
    the tcp over the mug before it descends. The differential constraint (eq. 5, Q) holds for any W.
    """

    sigma_threshold: float = 0.05
    damping_max: float = 0.0025  # lambda^2 at s_min = 0
    u_max: float = 3.0  # rad/s, bound on every label component
    w_lateral: float = 2.0  # weight of the tcp's position error across the goal's z axis (paper: 1)
    w_axial: float = 0.5  # weight of the error along the goal z axis, the approach axis (paper: 1)

    def __post_init__(self):
        for name in ("sigma_threshold", "damping_max", "u_max", "w_lateral", "w_axial"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ClfConfig.{name} must be > 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return {
            k: getattr(self, k) for k in ("sigma_threshold", "damping_max", "u_max", "w_lateral", "w_axial")
        }


#: The product's cLf: approach-shaped (lateral error decays 4x faster than depth, so the fingers enter
#: the cavity from above; the paper's equal weights drive a straight line that jams the fingers on the
#: rim in the simulator: 0/10 oracle grasps against 10/10 shaped).
DEFAULT_CLF = ClfConfig()
#: The paper's eq. 1 exactly (W = I).
PAPER_CLF = ClfConfig(w_lateral=1.0, w_axial=1.0)


def damped_inverse_apply(J: np.ndarray, g: np.ndarray, cfg: ClfConfig = DEFAULT_CLF) -> np.ndarray:
    """``J^-1 g`` away from singularities, the Q-weighted damped inverse near them (see ``ClfConfig``)."""
    s_min = np.linalg.svd(J, compute_uv=False)[-1]
    if s_min >= cfg.sigma_threshold:
        return np.linalg.solve(J, g)
    lam2 = cfg.damping_max * (1.0 - (s_min / cfg.sigma_threshold) ** 2)
    JtQ = J.T @ Q_DIFF
    return np.linalg.solve(JtQ @ J + lam2 * np.eye(6), JtQ @ g)


def clamp_norm_inf(u: np.ndarray, u_max: float) -> np.ndarray:
    """Scale ``u`` so that ``max |u_i| <= u_max``, keeping its direction."""
    m = float(np.max(np.abs(u)))
    return u * (u_max / m) if m > u_max else u


def clf_control(
    q: np.ndarray,
    T_base_goal: np.ndarray,
    tcp: np.ndarray = T_FLANGE_TCP,
    symmetry: Symmetry = MUG_SYMMETRY,
    cfg: ClfConfig = DEFAULT_CLF,
) -> tuple[float, np.ndarray]:
    """``(V, u)``: the cLf value and ``u = -J^-1 vee(grad V)`` (6,) rad/s before any gain (eq. 2)."""
    q = np.asarray(q, float)
    T_H, J = fk_and_body_jacobian(q, tcp)
    T_G = symmetric_goal(T_H, T_base_goal, symmetry)
    g = vee(clf_gradient(T_H, T_G, cfg.w_lateral, cfg.w_axial))
    u = -damped_inverse_apply(J, g, cfg)
    return clf_value(T_H, T_G, cfg.w_lateral, cfg.w_axial), clamp_norm_inf(u, cfg.u_max)


def clf_value_at(
    q: np.ndarray,
    T_base_goal: np.ndarray,
    tcp=T_FLANGE_TCP,
    symmetry=MUG_SYMMETRY,
    cfg: ClfConfig = DEFAULT_CLF,
) -> float:
    """V at joint angles q (symmetric goal re-solved at q)."""
    T_H = forward_kinematics(np.asarray(q, float), tcp)
    return clf_value(T_H, symmetric_goal(T_H, T_base_goal, symmetry), cfg.w_lateral, cfg.w_axial)


def jtqj(q: np.ndarray, tcp: np.ndarray = T_FLANGE_TCP) -> np.ndarray:
    """``J^T Q J`` (6x6) at q, the metric of the differential constraint (eq. 5)."""
    J = body_jacobian(np.asarray(q, float), tcp)
    return J.T @ Q_DIFF @ J


def differential_residual(
    JtQJ: np.ndarray, u: np.ndarray, V_q: float, V_perturbed: np.ndarray, d: np.ndarray
) -> np.ndarray:
    """Residuals (6,) of eq. 6: ``e_i^T J^T Q J u + (V(q + d_i e_i) - V(q)) / d_i``.

    ``V_perturbed[i] = V(q + d[i] e_i)``. Zero to first order in d when u is the cLf control (eq. 2)
    of V. The training loss applies the same formula to network outputs (torch); this is the numpy
    reference it is tested against.
    """
    return JtQJ @ np.asarray(u) + (np.asarray(V_perturbed) - V_q) / np.asarray(d)


def control_from_value_gradient(q: np.ndarray, dV_dq: np.ndarray, tcp: np.ndarray = T_FLANGE_TCP,
                                damping: float = 1e-4) -> np.ndarray:
    """eq. 5 solved for u: ``dV/dq = -J^T Q J u`` -> ``u = -(J^T Q J + damping I)^-1 dV/dq`` (6,) rad/s.

    For the exact cLf this is eq. 2's u (``J^T Q J`` is invertible away from singularities; ``damping``
    keeps it bounded near them). The runtime uses it to turn the q-gradient of the network's predicted V
    (finite differences over a batch of perturbed joint angles) into a control.
    """
    M = jtqj(np.asarray(q, float), tcp)
    return -np.linalg.solve(M + damping * np.eye(6), np.asarray(dV_dq, float))
