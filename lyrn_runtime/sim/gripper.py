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

    force: float = 15.0
    speed: float = 0.1

    def __post_init__(self):
        if not (0.0 < self.force <= 200.0):
            raise ValueError(f"gripper force must be in (0, 200] N, got {self.force}")
        if not (0.0 < self.speed <= 1.0):
            raise ValueError(f"gripper speed must be in (0, 1] m/s, got {self.speed}")


def _box(size, xyz, color) -> str:
    g = f'<geometry><box size="{size[0]} {size[1]} {size[2]}"/></geometry>'
    o = f'<origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}" rpy="0 0 0"/>'
    material = f'<material name="g{color}"><color rgba="{color}"/></material>'
    return f"<visual>{o}{g}{material}</visual><collision>{o}{g}</collision>"


def box_obj(size) -> str:
    """Wavefront OBJ text of a box centred at the origin (used as a convex-hull collision mesh)."""
    hx, hy, hz = (s / 2 for s in size)
    v = [(x, y, z) for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)]
    faces = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    return "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in v) + "".join(
        f"f {a} {b} {c}\nf {a} {c} {d}\n" for a, b, c, d in faces
    )


def gripper_urdf_links(parent: str = "flange", finger_mesh: str | None = None) -> str:
    """URDF links and joints of the gripper, attached to ``parent`` (the flange).

    ``finger_mesh``: path of ``box_obj(finger size)``; the fingers then collide as a convex hull
    (GJK/EPA), which Bullet handles robustly against the mug's thin wall boxes; its box-box detector
    misses some finger-wall contacts at oblique angles and lets the finger pass through the wall."""
    palm_h = PALM_BOTTOM - 0.03
    coupling = (
        '<visual><origin xyz="0 0 0.015"/><geometry><cylinder radius="0.032" length="0.03"/></geometry>'
        f'<material name="g{GRIPPER_COLOR}"><color rgba="{GRIPPER_COLOR}"/></material></visual>'
        '<collision><origin xyz="0 0 0.015"/><geometry><cylinder radius="0.032" length="0.03"/></geometry>'
        "</collision>"
    )
    parts = [
        '<link name="gripper_palm"><inertial><origin xyz="0 0 0.06"/><mass value="0.6"/>'
        '<inertia ixx="6e-4" ixy="0" ixz="0" iyy="6e-4" iyz="0" izz="4e-4"/></inertial>',
        coupling,
        _box((0.09, 0.05, palm_h), (0, 0, 0.03 + palm_h / 2), GRIPPER_COLOR),
        "</link>",
        f'<joint name="gripper_mount" type="fixed"><parent link="{parent}"/><child link="gripper_palm"/>'
        '<origin xyz="0 0 0" rpy="0 0 0"/></joint>',
    ]
    for name, sign in zip(FINGER_NAMES, (1, -1), strict=True):
        x0 = sign * (FINGER_GAP_CLOSED + FINGER_THICK / 2)
        parts += [
            f'<link name="{name}"><contact><lateral_friction value="{PAD_FRICTION}"/>'
            '<spinning_friction value="0.01"/></contact>'
            '<inertial><origin xyz="0 0 0"/><mass value="0.05"/>'
            '<inertia ixx="2e-5" ixy="0" ixz="0" iyy="2e-5" iyz="0" izz="3e-6"/></inertial>',
            _finger_geometry(finger_mesh),
            "</link>",
            f'<joint name="{name}_joint" type="prismatic"><parent link="gripper_palm"/><child link="{name}"/>'
            f'<origin xyz="{x0} 0 {PALM_BOTTOM + FINGER_LEN / 2}" rpy="0 0 0"/><axis xyz="{sign} 0 0"/>'
            f'<limit lower="0" upper="{STROKE}" effort="100" velocity="0.5"/></joint>',
        ]
    return "\n".join(parts)


def _finger_geometry(finger_mesh: str | None) -> str:
    size = (FINGER_THICK, FINGER_WIDTH, FINGER_LEN)
    if finger_mesh is None:
        return _box(size, (0, 0, 0), PAD_COLOR)
    g = f'<geometry><box size="{size[0]} {size[1]} {size[2]}"/></geometry>'
    return (
        f'<visual><origin xyz="0 0 0"/>{g}<material name="g{PAD_COLOR}">'
        f'<color rgba="{PAD_COLOR}"/></material>'
        f'</visual><collision><origin xyz="0 0 0"/><geometry><mesh filename="{finger_mesh}" scale="1 1 1"/>'
        "</geometry></collision>"
    )


class FingerDrive:
    """Position-controlled fingers of one robot body (pybullet client ``p`` module, body, joint ids)."""

    def __init__(self, p, client: int, body: int, joints: tuple[int, int], cfg: GripperConfig | None = None):
        self.p, self.client, self.body, self.joints = p, client, body, joints
        self.cfg = cfg or GripperConfig()
        self.target = 0.0
        # a parallel gripper's linkage moves both fingers together: gear the right finger to the left one
        c = p.createConstraint(
            body,
            joints[0],
            body,
            joints[1],
            p.JOINT_GEAR,
            [1, 0, 0],
            [0, 0, 0],
            [0, 0, 0],
            physicsClientId=client,
        )
        p.changeConstraint(c, gearRatio=-1, maxForce=200, erp=0.2, physicsClientId=client)

    def command(self, opening: float) -> None:
        """Drive both fingers towards ``opening`` (m per finger, 0 closed .. STROKE open)."""
        self.target = min(max(float(opening), 0.0), STROKE)
        for j in self.joints:
            self.p.setJointMotorControl2(
                self.body,
                j,
                self.p.POSITION_CONTROL,
                targetPosition=self.target,
                force=self.cfg.force,
                maxVelocity=self.cfg.speed,
                physicsClientId=self.client,
            )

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
        return (
            sum(self.p.getJointState(self.body, j, physicsClientId=self.client)[0] for j in self.joints) / 2
        )

    def speed(self) -> float:
        """Largest finger joint speed, m/s."""
        c = self.client
        return max(abs(self.p.getJointState(self.body, j, physicsClientId=c)[1]) for j in self.joints)


class SimGripper:
    """The ``lyrn_runtime.gripper.Gripper`` of the simulated fingers (``SimScene.gripper``).

    ``open()`` / ``close()`` block by default: they advance the simulation until the fingers rest (25
    control periods without motion) or ``timeout`` s pass, keeping the simulated watchdog quiet as a blocking
    controller call does. ``object_detected()`` mirrors the Robotiq ``OBJ`` report: after ``open()`` the
    fingers stopped more than ``DETECT_MARGIN`` short of the full stroke, after ``close()`` more than that
    away from closed. ``robot``: the ``SimRobot`` whose periods advance the simulation (None: raw physics
    steps)."""

    DETECT_MARGIN = 0.002  # m per finger
    MOVING_SPEED = 1e-3  # m/s: a finger faster than this is moving (the 25-period rest test, 2 um/period)
    CONTACT_DISTANCE = 5e-5  # m: a finger closer than this to another body touches it (as judge.py)

    def __init__(self, scene, robot=None):
        self.scene, self.robot = scene, robot
        self._target: float | None = None
        self._t_command = -1.0  # simulated time of the last command

    def _wait(self, timeout: float) -> None:
        if self.robot is None:
            self.scene.step(int(round(timeout / self.scene.config.time_step)))
            return
        still, t_end = 0, self.scene.time + timeout
        while self.scene.time < t_end and still < 25:
            self.robot.last_kick = self.scene.time
            prev = self.scene.gripper.opening()
            self.robot.advance(1)
            still = still + 1 if abs(self.scene.gripper.opening() - prev) < 2e-6 else 0

    def activate(self) -> None:
        """Nothing to do: the simulated fingers need no activation."""

    def open(self, blocking: bool = True, timeout: float = 1.0) -> bool:
        """Spread the fingers (against a mug's inner wall when they are in the cavity)."""
        self.scene.gripper.open()
        self._target, self._t_command = STROKE, self.scene.time
        if blocking:
            self._wait(timeout)
        return True

    def close(self, blocking: bool = True, timeout: float = 1.0) -> bool:
        self.scene.gripper.close()
        self._target, self._t_command = 0.0, self.scene.time
        if blocking:
            self._wait(timeout)
        return True

    def is_moving(self) -> bool:
        """A finger faster than ``MOVING_SPEED`` that touches nothing, or a command away from the fingers'
        position that no physics step has followed yet (the Robotiq's request not yet echoed). A finger
        pressing on an object counts as stopped, as the Robotiq's OBJ 1/2 report does: spread against a
        mug's wall the fingers can creep at 2-3 mm/s while the mug yields (table3 trajectory 194), which
        is a grasp, not a motion to wait for."""
        if self._target is not None and self.scene.time <= self._t_command:
            return abs(self.scene.gripper.opening() - self._target) > self.DETECT_MARGIN
        return self.scene.gripper.speed() > self.MOVING_SPEED and not self._touching()

    def _touching(self) -> bool:
        """A finger link has a contact point within ``CONTACT_DISTANCE`` of another body."""
        sc = self.scene
        for link in sc.finger_joints:
            for pt in sc.p.getContactPoints(bodyA=sc.robot_id, linkIndexA=link, physicsClientId=sc.client):
                if pt[2] != sc.robot_id and pt[8] <= self.CONTACT_DISTANCE:
                    return True
        return False

    def object_detected(self) -> bool:
        if self._target is None or self.is_moving():
            return False
        return abs(self.scene.gripper.opening() - self._target) > self.DETECT_MARGIN

    def opening(self) -> float:
        """Finger travel from closed, m per finger."""
        return self.scene.gripper.opening()

    def disconnect(self) -> None:
        """Nothing to release (the scene owns the fingers)."""
