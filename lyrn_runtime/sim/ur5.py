"""A UR5 (CB3) model for PyBullet generated from the DH table of ``lyrn_runtime.kinematics``.

Link ``k`` (``shoulder``, ``upper_arm``, ... ``wrist_3``) moves with joint ``k``; its URDF frame is
``T_base_{k-1} Rz(q_k)`` (DH frame ``k-1`` turned by the joint), and the fixed part of DH link ``k``
(``Tz(d_k) Tx(a_k) Rx(alpha_k)``) is the origin of joint ``k+1``. The ``flange`` link is fixed at DH
frame 6, so its pose equals ``forward_kinematics(q)`` exactly. Geometry: cylinders and capsules along
the DH skeleton (radii of the real arm), masses and inertias from the UR5 datasheet order of magnitude.
The gripper (``gripper.py``) is attached to ``flange`` in the same URDF.
"""

from __future__ import annotations

import numpy as np

from lyrn_runtime.kinematics import DH_A, DH_ALPHA, DH_D, QD_MAX, joint_frames

ARM_LINKS = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
ARM_JOINTS = tuple(
    f"{n}_joint" for n in ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
)
LINK_MASS = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)  # kg (UR5 URDF values)
JOINT_EFFORT = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # N m
BASE_RADIUS, BASE_HEIGHT = 0.075, 0.080  # m, base cylinder standing on the table (z = 0)
ARM_COLOR = (0.7, 0.72, 0.75, 1.0)
JOINT_COLOR = (0.25, 0.35, 0.55, 1.0)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.12g}" for x in v)


def rpy_from_matrix(R: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed-axis x, y, z: ``R = Rz(yaw) Ry(pitch) Rx(roll)``) of a rotation."""
    pitch = np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0]))
    if abs(np.cos(pitch)) < 1e-9:  # gimbal lock: put everything in yaw
        return np.array([0.0, pitch, np.arctan2(-R[0, 1], R[1, 1])])
    return np.array([np.arctan2(R[2, 1], R[2, 2]), pitch, np.arctan2(R[1, 0], R[0, 0])])


def origin_xml(T: np.ndarray) -> str:
    return f'<origin xyz="{_fmt(T[:3, 3])}" rpy="{_fmt(rpy_from_matrix(T[:3, :3]))}"/>'


def segment_pose(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Pose (4,4) of a cylinder whose z axis runs from point a to point b (centre in the middle), length."""
    d = np.asarray(b, float) - np.asarray(a, float)
    L = float(np.linalg.norm(d))
    z = d / L
    x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = (np.asarray(a) + np.asarray(b)) / 2
    return T, L


def cylinder_xml(T: np.ndarray, radius: float, length: float, color=ARM_COLOR, capsule: bool = False) -> str:
    geom = "capsule" if capsule else "cylinder"
    g = f'<geometry><{geom} radius="{radius:.6g}" length="{length:.6g}"/></geometry>'
    rgba = _fmt(color)
    return (
        f'<visual>{origin_xml(T)}{g}<material name="m{abs(hash(rgba)) % 997}"><color rgba="{rgba}"/>'
        f"</material></visual><collision>{origin_xml(T)}{g}</collision>"
    )


def inertial_xml(mass: float, com: np.ndarray, radius: float, length: float) -> str:
    """Solid cylinder inertia about its own axes (axis along link z is a fair approximation)."""
    i_ax = 0.5 * mass * radius**2
    i_tr = mass * (3 * radius**2 + length**2) / 12
    return (
        f'<inertial><origin xyz="{_fmt(com)}" rpy="0 0 0"/><mass value="{mass:.6g}"/>'
        f'<inertia ixx="{i_tr:.6g}" ixy="0" ixz="0" iyy="{i_tr:.6g}" iyz="0" izz="{i_ax:.6g}"/></inertial>'
    )


def _link_geometry() -> list[list[tuple[np.ndarray, np.ndarray, float]]]:
    """For each arm link, segments (a, b, radius) in that link's frame, built from the q = 0 skeleton."""
    F = joint_frames(np.zeros(6))  # at q = 0 the frame of link k is F[k-1]
    P = [f[:3, 3] for f in F]
    Z = [f[:3, 2] for f in F]  # joint k+1 axis is Z[k]
    world = [
        # shoulder: housing along the joint-2 axis at the shoulder
        [(P[1] - 0.065 * Z[1], P[1] + 0.065 * Z[1], 0.056)],
        # upper arm: tube from shoulder to elbow (ends kept clear of the joint housings)
        [(P[1] + 0.09 * (P[2] - P[1]) / 0.425, P[2] - 0.05 * (P[2] - P[1]) / 0.425, 0.043)],
        # forearm: elbow housing along the joint-3 axis, then the tube to the wrist
        [
            (P[2] - 0.055 * Z[2], P[2] + 0.055 * Z[2], 0.046),
            (P[2] + 0.06 * (P[3] - P[2]) / 0.39225, P[3], 0.033),
        ],
        # wrist 1 (along its own axis to the wrist-2 axis), wrist 2, wrist 3 (to the flange face)
        [(P[3] - 0.04 * Z[3], P[4], 0.0375)],
        [(P[4], P[5], 0.0375)],
        [(P[5], P[6] - 0.005 * Z[6], 0.0375)],
    ]
    out = []
    for k, segs in enumerate(world):
        T_link_world = np.linalg.inv(F[k])
        out.append(
            [
                (
                    T_link_world[:3, :3] @ a + T_link_world[:3, 3],
                    T_link_world[:3, :3] @ b + T_link_world[:3, 3],
                    r,
                )
                for a, b, r in segs
            ]
        )
    return out


def arm_urdf_links() -> str:
    """URDF text of the base, the six arm links and joints, and the fixed ``flange`` link."""
    parts = [
        '<link name="base_link">',
        inertial_xml(4.0, np.array([0, 0, BASE_HEIGHT / 2]), BASE_RADIUS, BASE_HEIGHT),
        cylinder_xml(
            np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.005 + BASE_HEIGHT / 2], [0, 0, 0, 1.0]]),
            BASE_RADIUS,
            BASE_HEIGHT,
            JOINT_COLOR,
        ),
        "</link>",
    ]
    geometry = _link_geometry()
    parent = "base_link"
    T_fixed = np.eye(4)  # fixed part of the previous DH link
    for k in range(6):
        segs = geometry[k]
        visuals = []
        for j, (a, b, r) in enumerate(segs):
            T, L = segment_pose(a, b)
            capsule = k in (1, 2) and j == len(segs) - 1
            visuals.append(cylinder_xml(T, r, L, JOINT_COLOR if (j == 0 and k != 1) else ARM_COLOR, capsule))
        com = np.mean([(a + b) / 2 for a, b, _ in segs], axis=0)
        length = max(np.linalg.norm(b - a) for a, b, _ in segs)
        parts += [
            f'<link name="{ARM_LINKS[k]}">',
            inertial_xml(LINK_MASS[k], com, segs[0][2], length),
            *visuals,
            "</link>",
        ]
        parts.append(
            f'<joint name="{ARM_JOINTS[k]}" type="revolute"><parent link="{parent}"/>'
            f'<child link="{ARM_LINKS[k]}"/>'
            f'{origin_xml(T_fixed)}<axis xyz="0 0 1"/>'
            f'<limit lower="{-2 * np.pi:.9f}" upper="{2 * np.pi:.9f}" effort="{JOINT_EFFORT[k]}" '
            f'velocity="{QD_MAX[k]}"/><dynamics damping="0.0" friction="0.0"/></joint>'
        )
        T_fixed = _dh_fixed(k)
        parent = ARM_LINKS[k]
    parts += [
        '<link name="flange"><inertial><origin xyz="0 0 0"/><mass value="0.01"/>'
        '<inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/></inertial></link>',
        '<joint name="flange_joint" type="fixed"><parent link="wrist_3"/><child link="flange"/>'
        f"{origin_xml(T_fixed)}"
        "</joint>",
    ]
    return "\n".join(parts)


def _dh_fixed(k: int) -> np.ndarray:
    """``Tz(d_k) Tx(a_k) Rx(alpha_k)`` of DH link k (0-based) as a 4x4."""
    ca, sa = np.cos(DH_ALPHA[k]), np.sin(DH_ALPHA[k])
    return np.array([[1.0, 0, 0, DH_A[k]], [0, ca, -sa, 0], [0, sa, ca, DH_D[k]], [0, 0, 0, 1.0]])


def robot_urdf(tool_links: str = "") -> str:
    """The complete URDF: arm plus optional tool links (attached to ``flange`` by the caller's joints)."""
    return f'<?xml version="1.0"?>\n<robot name="lyrn_ur5">\n{arm_urdf_links()}\n{tool_links}\n</robot>\n'
