"""UR5 (CB3) forward kinematics, analytic body Jacobian and a numerical inverse kinematics.

Frames: ``T_a_b`` is the pose of frame b in frame a (4x4). The base frame is the UR controller's
base frame (the one ``getActualTCPPose`` reports), not ROS ``base_link`` (which is rotated by pi
about z). Joint vectors ``q`` are ``(6,)`` in rad. Twists are ordered ``(omega, v)``.

DH parameters are the ones Universal Robots publishes for the UR5 CB3 (standard DH:
``T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# --- UR5 CB3 DH table (metres, radians) --------------------------------------------------------
DH_D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
DH_A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

# --- Joint limits (UR5 datasheet) --------------------------------------------------------------
Q_MIN = np.full(6, -2.0 * np.pi)  # rad, every joint +-360 deg
Q_MAX = np.full(6, 2.0 * np.pi)
QD_MAX = np.full(6, 3.15)  # rad/s, UR5 joint speed limit (180 deg/s)
QDD_MAX = np.full(6, 15.0)  # rad/s^2, a conservative acceleration bound for speedJ

# --- Tool frame ---------------------------------------------------------------------------------
GRIPPER_LENGTH = 0.16  # m, flange face to fingertips of the simulated two-finger gripper
#: Pose of the gripper TCP (between the fingertips) in the flange frame. The TCP z axis is the
#: approach axis (the flange z axis), so it aligns with a goal frame whose z points into the mug.
T_FLANGE_TCP = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, GRIPPER_LENGTH], [0.0, 0.0, 0.0, 1.0]]
)

# Elbow-up, tool-down home posture used as the first IK seed and by the simulator.
Q_HOME = np.array([np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])


def _check_q(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"q must have shape (6,), got {q.shape}")
    return q


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Standard DH link transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)`` (4x4)."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


#: the constant entries of the six DH link transforms (row 2 and 3), filled per call by ``_frames``
_CA, _SA = np.cos(DH_ALPHA), np.sin(DH_ALPHA)
_LINK_CONST = np.zeros((6, 4, 4))
_LINK_CONST[:, 2, 1], _LINK_CONST[:, 2, 2], _LINK_CONST[:, 2, 3] = _SA, _CA, DH_D
_LINK_CONST[:, 3, 3] = 1.0


def _frames(q: np.ndarray) -> np.ndarray:
    """(7, 4, 4): ``T_base_0`` (identity) and the frame after each DH link, for a checked q (6,) rad.

    ``dh_transform``'s entries for all six links at once, then the same left-to-right products, so the
    result equals chaining ``dh_transform`` bit for bit (``tests/runtime/test_kinematics.py``) at about
    half the cost: the control loop's kinematics run every 2 ms period of a grasp's lift."""
    ct, st = np.cos(q), np.sin(q)
    A = _LINK_CONST.copy()
    A[:, 0, 0], A[:, 0, 1], A[:, 0, 2], A[:, 0, 3] = ct, -st * _CA, st * _SA, DH_A * ct
    A[:, 1, 0], A[:, 1, 1], A[:, 1, 2], A[:, 1, 3] = st, ct * _CA, -ct * _SA, DH_A * st
    F = np.empty((7, 4, 4))
    F[0] = np.eye(4)
    for i in range(6):
        np.matmul(F[i], A[i], out=F[i + 1])
    return F


def joint_frames(q: np.ndarray) -> list[np.ndarray]:
    """``[T_base_0, T_base_1, ..., T_base_6]``: the base frame and the frame after each DH link."""
    return list(_frames(_check_q(q)))


def forward_kinematics(q: np.ndarray, tcp: np.ndarray | None = None) -> np.ndarray:
    """``T_base_flange`` (4x4), or ``T_base_tcp`` when ``tcp`` = ``T_flange_tcp`` is given."""
    T = _frames(_check_q(q))[-1]
    return T if tcp is None else T @ np.asarray(tcp, dtype=float)


def skew(w: np.ndarray) -> np.ndarray:
    """``[w]_x`` (3x3) so that ``skew(w) @ v = cross(w, v)``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _space_jacobian(frames) -> np.ndarray:
    """(6, 6) from the joint frames (a list, or ``_frames``' array): joint i+1 rotates about z of frame i;
    the rows ``(omega; v)``, ``v = -omega x p`` (the velocity of the point at the base origin)."""
    F = frames if isinstance(frames, np.ndarray) else np.stack(frames[:6])
    z, p = F[:6, :3, 2], F[:6, :3, 3]
    J = np.empty((6, 6))
    J[:3] = z.T
    J[3] = p[:, 1] * z[:, 2] - p[:, 2] * z[:, 1]  # p x z, by components
    J[4] = p[:, 2] * z[:, 0] - p[:, 0] * z[:, 2]
    J[5] = p[:, 0] * z[:, 1] - p[:, 1] * z[:, 0]
    return J


def space_jacobian(q: np.ndarray) -> np.ndarray:
    """Spatial Jacobian (6x6) of the flange in the base frame, rows ``(omega; v)``."""
    return _space_jacobian(_frames(_check_q(q)))


def fk_and_body_jacobian(q: np.ndarray, tcp: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(T_base_tcp, J_body)`` from one pass over the joint frames (the hot path of the cLf).

    ``J_body = Ad(inv(T)) J_space`` with ``Ad(inv(T)) = [[R^T, 0], [-R^T [p]x, R^T]]``.
    """
    frames = _frames(_check_q(q))
    T = frames[-1] if tcp is None else frames[-1] @ np.asarray(tcp, dtype=float)
    Js = _space_jacobian(frames)
    R, p = T[:3, :3], T[:3, 3]
    Jb = np.empty((6, 6))
    Jb[:3] = R.T @ Js[:3]
    Jb[3:] = R.T @ (Js[3:] - skew(p) @ Js[:3])
    return T, Jb


def body_jacobian(q: np.ndarray, tcp: np.ndarray | None = None) -> np.ndarray:
    """Body Jacobian (6x6) of the flange (or tcp) in its own frame: ``vee(inv(T) dT) = J dq``."""
    return fk_and_body_jacobian(q, tcp)[1]


# --- Inverse kinematics ---------------------------------------------------------------------------
def pose_error(T_current: np.ndarray, T_target: np.ndarray) -> np.ndarray:
    """Body-frame twist error ``(omega, v)`` (6,) with ``exp(err^) ~= inv(T_current) T_target``."""
    from lyrn_runtime.se3 import log_se3  # local import keeps this module's import graph flat

    return log_se3(np.linalg.inv(T_current) @ T_target)


def wrap_to_pi(q: np.ndarray) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``."""
    return (np.asarray(q) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class IKConfig:
    """Damped-least-squares IK settings."""

    max_iter: int = 200
    damping: float = 1e-3  # DLS lambda^2 (dimensionless, on the normalised body Jacobian)
    tol_pos: float = 1e-5  # m
    tol_rot: float = 1e-4  # rad
    n_random_seeds: int = 8
    max_step: float = 0.4  # rad, per-iteration joint step bound
    seeds: tuple = field(default_factory=tuple)

    def __post_init__(self):
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        if not (0.0 < self.damping < 1.0):
            raise ValueError(f"damping must be in (0, 1), got {self.damping}")


@dataclass
class IKResult:
    success: bool
    q: np.ndarray | None
    pos_error: float  # m
    rot_error: float  # rad
    iterations: int


def elbow_up(q: np.ndarray) -> bool:
    """True when the elbow lies above the line from shoulder to wrist (the usual tabletop posture)."""
    frames = joint_frames(q)
    shoulder, elbow, wrist = frames[1][:3, 3], frames[2][:3, 3], frames[3][:3, 3]
    t = np.clip(
        np.dot(elbow - shoulder, wrist - shoulder) / max(np.sum((wrist - shoulder) ** 2), 1e-12), 0, 1
    )
    return bool(elbow[2] > (shoulder + t * (wrist - shoulder))[2])


def _dls_solve(T_target, q0, tcp, cfg: IKConfig) -> tuple[np.ndarray, float, float, int]:
    q = np.array(q0, dtype=float)
    for it in range(1, cfg.max_iter + 1):
        T = forward_kinematics(q, tcp)
        err = pose_error(T, T_target)
        e_rot, e_pos = np.linalg.norm(err[:3]), np.linalg.norm(T_target[:3, 3] - T[:3, 3])
        if e_pos < cfg.tol_pos and e_rot < cfg.tol_rot:
            return q, e_pos, e_rot, it
        J = body_jacobian(q, tcp)
        dq = J.T @ np.linalg.solve(J @ J.T + cfg.damping * np.eye(6), err)
        n = np.max(np.abs(dq))
        if n > cfg.max_step:
            dq *= cfg.max_step / n
        q = q + dq
    T = forward_kinematics(q, tcp)
    return (
        q,
        float(np.linalg.norm(T_target[:3, 3] - T[:3, 3])),
        float(np.linalg.norm(pose_error(T, T_target)[:3])),
        cfg.max_iter,
    )


def inverse_kinematics(
    T_base_target: np.ndarray,
    tcp: np.ndarray | None = None,
    q_seed: np.ndarray | None = None,
    cfg: IKConfig | None = None,
    rng: np.random.Generator | None = None,
    require_elbow_up: bool = True,
) -> IKResult:
    """Joint angles placing the flange (or tcp) at ``T_base_target``; damped least squares from several seeds.

    Seeds, in order: ``q_seed`` (if given), ``Q_HOME``, ``cfg.seeds``, then random ones around home. The
    first seed that converges to an admissible solution wins (within the joint limits, and elbow up when
    ``require_elbow_up``), its angles wrapped to the equivalent closest to the first seed. Never returns a
    wrong answer: ``success`` is False and ``q`` None when no seed converged; the errors reported then are
    the smallest reached.
    """
    cfg = cfg or IKConfig()
    rng = rng or np.random.default_rng(0)
    seeds = ([np.asarray(q_seed, float)] if q_seed is not None else []) + [Q_HOME] + list(cfg.seeds)
    seeds += [Q_HOME + rng.uniform(-1.0, 1.0, 6) for _ in range(cfg.n_random_seeds)]
    best_err, iters = (np.inf, np.inf), 0
    for s in seeds:
        q, e_pos, e_rot, it = _dls_solve(T_base_target, s, tcp, cfg)
        iters += it
        if e_pos < cfg.tol_pos and e_rot < cfg.tol_rot:
            q = seeds[0] + wrap_to_pi(q - seeds[0])  # closest equivalent to the first seed
            if np.any(q < Q_MIN) or np.any(q > Q_MAX):
                continue
            if not require_elbow_up or elbow_up(q):
                return IKResult(True, q, e_pos, e_rot, iters)
        if (e_pos, e_rot) < best_err:
            best_err = (e_pos, e_rot)
    return IKResult(False, None, float(best_err[0]), float(best_err[1]), iters)
