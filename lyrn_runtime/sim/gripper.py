"""The two-finger parallel gripper on the UR5 flange (URDF links and finger control).

Flange frame, z = approach axis: a coupling cylinder and a palm box (z in [0, 0.095] m), then two
box fingers on prismatic joints along +-x whose tips end at z = ``GRIPPER_LENGTH`` (0.16 m), so the
TCP ``T_FLANGE_TCP`` lies between the fingertips. Closed (joint 0) the fingers touch side by side and
form a 24 x 22 mm probe; ``open`` drives them outwards with a bounded force so that they press on the
inner wall of a mug (the paper's grasp: the fingers enter the cavity, then spread). The finger pads
have high friction (``PAD_FRICTION``).
"""

from __future__ import annotations

from dataclasses import dataclass

from lyrn_runtime.kinematics import GRIPPER_LENGTH

PALM_BOTTOM = 0.095  # m, flange z of the palm's lower face (= finger roots)
FINGER_THICK, FINGER_WIDTH = 0.012, 0.022  # m, along the opening axis x, along y
FINGER_LEN = GRIPPER_LENGTH - PALM_BOTTOM  # 0.065 m
FINGER_GAP_CLOSED = 0.001  # m, half gap between the closed fingers
STROKE = 0.045  # m per finger: fully open the outer faces reach 0.058 m (> a 0.040 m mug radius)
PAD_FRICTION = 2.0
FINGER_NAMES = ("finger_left", "finger_right")
GRIPPER_COLOR = "0.15 0.15 0.17 1"
PAD_COLOR = "0.05 0.05 0.05 1"


@dataclass(frozen=True)
class GripperConfig:
    """Finger drive: ``force`` N per finger, ``speed`` m/s."""

    force: float = 40.0
    speed: float = 0.1

    def __post_init__(self):
        if not (0.0 < self.force <= 200.0):
            raise ValueError(f"gripper force must be in (0, 200] N, got {self.force}")
        if not (0.0 < self.speed <= 1.0):
            raise ValueError(f"gripper speed must be in (0, 1] m/s, got {self.speed}")


def _box(size, xyz, color) -> str:
    g = f'<geometry><box size="{size[0]} {size[1]} {size[2]}"/></geometry>'
    o = f'<origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}" rpy="0 0 0"/>'
    return f'<visual>{o}{g}<material name="g{color}"><color rgba="{color}"/></material></visual><collision>{o}{g}</collision>'


def gripper_urdf_links(parent: str = "flange") -> str:
    """URDF links and joints of the gripper, attached to ``parent`` (the flange)."""
    palm_h = PALM_BOTTOM - 0.03
    coupling = ('<visual><origin xyz="0 0 0.015"/><geometry><cylinder radius="0.032" length="0.03"/></geometry>'
                f'<material name="g{GRIPPER_COLOR}"><color rgba="{GRIPPER_COLOR}"/></material></visual>'
                '<collision><origin xyz="0 0 0.015"/><geometry><cylinder radius="0.032" length="0.03"/></geometry>'
                "</collision>")
    parts = [
        '<link name="gripper_palm"><inertial><origin xyz="0 0 0.06"/><mass value="0.6"/>'
        '<inertia ixx="6e-4" ixy="0" ixz="0" iyy="6e-4" iyz="0" izz="4e-4"/></inertial>',
        coupling,
        _box((0.09, 0.05, palm_h), (0, 0, 0.03 + palm_h / 2), GRIPPER_COLOR),
        "</link>",
        f'<joint name="gripper_mount" type="fixed"><parent link="{parent}"/><child link="gripper_palm"/>'
        '<origin xyz="0 0 0" rpy="0 0 0"/></joint>',
    ]
    for name, sign in zip(FINGER_NAMES, (1, -1)):
        x0 = sign * (FINGER_GAP_CLOSED + FINGER_THICK / 2)
        parts += [
            f'<link name="{name}"><contact><lateral_friction value="{PAD_FRICTION}"/>'
            '<spinning_friction value="0.01"/></contact>'
            '<inertial><origin xyz="0 0 0"/><mass value="0.05"/>'
            '<inertia ixx="2e-5" ixy="0" ixz="0" iyy="2e-5" iyz="0" izz="3e-6"/></inertial>',
            _box((FINGER_THICK, FINGER_WIDTH, FINGER_LEN), (0, 0, 0), PAD_COLOR),
            "</link>",
            f'<joint name="{name}_joint" type="prismatic"><parent link="gripper_palm"/><child link="{name}"/>'
            f'<origin xyz="{x0} 0 {PALM_BOTTOM + FINGER_LEN / 2}" rpy="0 0 0"/><axis xyz="{sign} 0 0"/>'
            f'<limit lower="0" upper="{STROKE}" effort="100" velocity="0.5"/></joint>',
        ]
    return "\n".join(parts)


class FingerDrive:
    """Position-controlled fingers of one robot body (pybullet client ``p`` module, body, joint ids)."""

    def __init__(self, p, client: int, body: int, joints: tuple[int, int], cfg: GripperConfig | None = None):
        self.p, self.client, self.body, self.joints = p, client, body, joints
        self.cfg = cfg or GripperConfig()
        self.target = 0.0

    def command(self, opening: float) -> None:
        """Drive both fingers towards ``opening`` (m per finger, 0 closed .. STROKE open)."""
        self.target = min(max(float(opening), 0.0), STROKE)
        for j in self.joints:
            self.p.setJointMotorControl2(self.body, j, self.p.POSITION_CONTROL, targetPosition=self.target,
                                         force=self.cfg.force, maxVelocity=self.cfg.speed,
                                         physicsClientId=self.client)

    def open(self) -> None:
        self.command(STROKE)

    def close(self) -> None:
        self.command(0.0)

    def reset_closed(self) -> None:
        """Kinematic reset to closed (no physics)."""
        for j in self.joints:
            self.p.resetJointState(self.body, j, 0.0, 0.0, physicsClientId=self.client)
        self.close()

    def opening(self) -> float:
        """Mean finger travel from closed, m."""
        return sum(self.p.getJointState(self.body, j, physicsClientId=self.client)[0] for j in self.joints) / 2
