"""UR5 kinematics as a parameter-free torch layer, for the network's kinematic head.

The regression head cannot learn the UR5's forward kinematics and the inverse of its Jacobian to
centimetre precision from a few epochs of data; both are known exactly. This module computes them
inside the graph from the joint angles alone, with ONNX-exportable ops only (sin, cos, matmul,
slice, concat), so the exported model still takes ``(image, q)`` and nothing else:

- ``tcp_pose(q)``: ``T_base_tcp`` as ``p`` (B, 3) m and ``R`` (B, 3, 3), the same DH chain and tool
  offset as ``lyrn_runtime.kinematics.forward_kinematics(q, T_FLANGE_TCP)``.
- ``tcp_jacobian(q)``: (B, 6, 6) rows ``(omega; v)``, the angular velocity and the linear velocity of
  the TCP point, both in the base frame: ``[omega; v_tcp] = J dq``.
- ``damped_pinv(J)``: ``(J^T J + lam2 I)^-1 J^T`` (B, 6, 6) by a fixed number of Newton-Schulz
  iterations (matmuls only; ONNX has no matrix inverse). It need not be exact: the head learns the
  task-space twist ``w`` it multiplies, so ``M(q)`` only has to be a smooth, well-conditioned basis.

q is (B, 6) rad; the functions work in q's dtype (``kinematic_features`` in float64 inside).
"""

from __future__ import annotations

import math

import torch

from lyrn_runtime.kinematics import DH_A, DH_ALPHA, DH_D, T_FLANGE_TCP

#: Damping of the pseudo-inverse (m^2): bounds |M| by 1 / (2 sqrt(lam2)) ~ 16 at a singularity and
#: leaves M within 10 % of J^-1 where sigma_min(J) >= 0.1.
PINV_DAMPING = 1e-3
#: Newton-Schulz iterations: an eigen-direction's residual from X0 = I / trace(A) shrinks as
#: (1 - lam / trace)^(2^k); with trace(A) <= ~10 and lam >= lam2 that is below 1e-16 after 19 iterations,
#: so 28 leave margin (the tests compare with ``np.linalg.solve`` to 1e-9, in float64).
PINV_ITERATIONS = 28
#: Length of ``kinematic_features``: [sin q, cos q] 12, tcp position 3, tcp rotation 9.
KIN_FEATURE_DIM = 24


def _dh(theta: torch.Tensor, d: float, a: float, alpha: float) -> torch.Tensor:
    """(B,) rad -> (B, 4, 4) standard DH transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``."""
    ct, st = torch.cos(theta), torch.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    zero, one = torch.zeros_like(theta), torch.ones_like(theta)
    rows = [
        torch.stack([ct, -st * ca, st * sa, a * ct], dim=-1),
        torch.stack([st, ct * ca, -ct * sa, a * st], dim=-1),
        torch.stack([zero, zero + sa, zero + ca, zero + d], dim=-1),
        torch.stack([zero, zero, zero, one], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def joint_frames(q: torch.Tensor) -> list[torch.Tensor]:
    """(B, 6) rad -> ``[T_base_0, ..., T_base_6]`` (each (B, 4, 4)), as ``kinematics.joint_frames``."""
    B = q.shape[0]
    T = torch.eye(4, dtype=q.dtype, device=q.device).expand(B, 4, 4)
    frames = [T]
    for i in range(6):
        T = T @ _dh(q[:, i], float(DH_D[i]), float(DH_A[i]), float(DH_ALPHA[i]))
        frames.append(T)
    return frames


def _tcp(frames: list[torch.Tensor]) -> torch.Tensor:
    tool = torch.as_tensor(T_FLANGE_TCP, dtype=frames[-1].dtype, device=frames[-1].device)
    return frames[-1] @ tool  # (B, 4, 4)


def tcp_pose(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 6) rad -> (p (B, 3) m, R (B, 3, 3)) of ``T_base_tcp``."""
    T = _tcp(joint_frames(q))
    return T[:, :3, 3], T[:, :3, :3]


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise cross product of (B, 3) tensors with slices only (ONNX-friendly)."""
    a0, a1, a2 = a[:, 0:1], a[:, 1:2], a[:, 2:3]
    b0, b1, b2 = b[:, 0:1], b[:, 1:2], b[:, 2:3]
    return torch.cat([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=1)


def _jacobian(frames: list[torch.Tensor], p_tcp: torch.Tensor) -> torch.Tensor:
    cols = []
    for i in range(6):
        z, p = frames[i][:, :3, 2], frames[i][:, :3, 3]  # joint i+1 turns about z of frame i
        cols.append(torch.cat([z, _cross(z, p_tcp - p)], dim=1))  # (B, 6): (omega; v at the tcp)
    return torch.stack(cols, dim=2)  # (B, 6, 6)


def tcp_jacobian(q: torch.Tensor) -> torch.Tensor:
    """(B, 6) rad -> (B, 6, 6): ``[omega; v_tcp]`` (base frame) per unit joint velocity."""
    frames = joint_frames(q)
    return _jacobian(frames, _tcp(frames)[:, :3, 3])


def damped_pinv(
    J: torch.Tensor, lam2: float = PINV_DAMPING, iterations: int = PINV_ITERATIONS
) -> torch.Tensor:
    """(B, 6, 6) -> ``(J^T J + lam2 I)^-1 J^T`` by Newton-Schulz on the SPD normal matrix."""
    eye = torch.eye(J.shape[-1], dtype=J.dtype, device=J.device)
    A = J.transpose(1, 2) @ J + lam2 * eye  # (B, 6, 6) SPD
    trace = (A * eye).sum(dim=(1, 2))  # (B,)
    X = eye / trace[:, None, None]  # eigenvalues of X A in (0, 1]
    for _ in range(iterations):
        X = X @ (2.0 * eye - A @ X)
    return X @ J.transpose(1, 2)


def kinematic_features(q: torch.Tensor, with_pinv: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(B, 6) rad -> (features (B, 24) = [sin q, cos q, p_tcp, R_tcp (row-major)], M (B, 6, 6)).

    ``M = damped_pinv(tcp_jacobian(q))`` maps a base-frame TCP twist ``(omega; v)`` to joint
    velocities; the kinematic head outputs ``u = M w``. ``with_pinv=False`` skips M (returns None), for
    passes that only need V (the Siamese branch). Computed in float64 and returned in q's dtype:
    near a singularity float32 rounding in the Newton-Schulz iterations reaches 1 % of M, and torch and
    onnxruntime would then disagree by more than the export's parity tolerance.
    """
    qd = q.to(torch.float64)
    frames = joint_frames(qd)
    T = _tcp(frames)
    p, R = T[:, :3, 3], T[:, :3, :3]
    feats = torch.cat([torch.sin(qd), torch.cos(qd), p, R.reshape(-1, 9)], dim=1)
    if not with_pinv:
        return feats.to(q.dtype), None
    M = damped_pinv(_jacobian(frames, p))
    return feats.to(q.dtype), M.to(q.dtype)
