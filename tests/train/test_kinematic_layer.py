"""The torch kinematic layer against lyrn_runtime.kinematics (numpy) and numpy's linear algebra."""

import numpy as np
import torch

from lyrn_runtime import kinematics as K
from lyrn_train import kinematic_layer as kl
from lyrn_train.network import LyrnNet
from lyrn_train.presets import get_preset


def _tcp_jacobian_reference(q):
    """(omega; v_tcp) Jacobian from the numpy spatial Jacobian: v_tcp = v_origin + omega x p."""
    T = K.forward_kinematics(q, K.T_FLANGE_TCP)
    Js = K.space_jacobian(q)
    J = Js.copy()
    J[3:] = Js[3:] - K.skew(T[:3, 3]) @ Js[:3]
    return T, J


def test_tcp_pose_and_jacobian_match_numpy():
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (50, 6))
    qt = torch.tensor(q, dtype=torch.float64)
    p, R = kl.tcp_pose(qt)
    J = kl.tcp_jacobian(qt)
    for i in range(len(q)):
        T, Jr = _tcp_jacobian_reference(q[i])
        np.testing.assert_allclose(p[i].numpy(), T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(R[i].numpy(), T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(J[i].numpy(), Jr, atol=1e-12)


def test_tcp_jacobian_against_finite_differences():
    rng = np.random.default_rng(1)
    q = torch.tensor(rng.uniform(-np.pi, np.pi, (5, 6)), dtype=torch.float64)
    J = kl.tcp_jacobian(q)
    h = 1e-6
    for i in range(6):
        dq = torch.zeros(6, dtype=torch.float64)
        dq[i] = h
        p1, R1 = kl.tcp_pose(q + dq)
        p0, R0 = kl.tcp_pose(q - dq)
        v = (p1 - p0) / (2 * h)
        dR = (R1 - R0) / (2 * h)
        _, R = kl.tcp_pose(q)
        W = dR @ R.transpose(1, 2)  # [omega]_x
        omega = torch.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], dim=1)
        torch.testing.assert_close(J[:, 3:, i], v, atol=1e-7, rtol=0)
        torch.testing.assert_close(J[:, :3, i], omega, atol=1e-7, rtol=0)


def test_damped_pinv_matches_solve():
    rng = np.random.default_rng(2)
    q = torch.tensor(rng.uniform(-np.pi, np.pi, (200, 6)), dtype=torch.float64)
    J = kl.tcp_jacobian(q).numpy()
    M = kl.damped_pinv(torch.tensor(J)).numpy()
    for i in range(len(J)):
        ref = np.linalg.solve(J[i].T @ J[i] + kl.PINV_DAMPING * np.eye(6), J[i].T)
        np.testing.assert_allclose(M[i], ref, atol=1e-9 * max(1.0, np.abs(ref).max()))


def test_features_layout_and_dtype():
    q = torch.tensor(K.Q_HOME[None], dtype=torch.float32)
    feats, M = kl.kinematic_features(q)
    assert feats.shape == (1, kl.KIN_FEATURE_DIM) and M.shape == (1, 6, 6)
    assert feats.dtype == torch.float32 and M.dtype == torch.float32
    T = K.forward_kinematics(K.Q_HOME, K.T_FLANGE_TCP)
    np.testing.assert_allclose(feats[0, :6].numpy(), np.sin(K.Q_HOME), atol=1e-6)
    np.testing.assert_allclose(feats[0, 6:12].numpy(), np.cos(K.Q_HOME), atol=1e-6)
    np.testing.assert_allclose(feats[0, 12:15].numpy(), T[:3, 3], atol=1e-6)
    np.testing.assert_allclose(feats[0, 15:].numpy(), T[:3, :3].ravel(), atol=1e-6)


def test_kinematic_head_outputs_m_times_twist():
    """u of the kinematic head is M(q) applied to the regression branch's last 6 outputs."""
    p = get_preset("tiny")
    assert p.kinematic_head
    torch.manual_seed(0)
    m = LyrnNet(p).eval()
    f = torch.randn(2, p.fpn_channels, p.grid, p.grid)
    q = torch.tensor(np.random.default_rng(3).uniform(-2, 2, (2, 6)), dtype=torch.float32)
    with torch.no_grad():
        _, V, u = m.head(f, q)
        feats, _ = kl.kinematic_features(q)
        x = torch.relu(m.embed(f) + m.embed_kin(feats)[:, :, None, None])
        reg = m.reg_branch(m.trunk(x)).permute(0, 2, 3, 1).double().numpy()
    for b in range(2):
        _, J = _tcp_jacobian_reference(q[b].double().numpy())
        M = np.linalg.solve(J.T @ J + kl.PINV_DAMPING * np.eye(6), J.T)
        ref = reg[b, ..., 1:] @ M.T  # (S, S, 6)
        np.testing.assert_allclose(u[b].numpy(), ref, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(V[b].numpy(), reg[b, ..., 0], rtol=1e-5, atol=1e-6)
