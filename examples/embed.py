"""Drive the LyRN policy from your own control loop (no lyrn loop runner, no simulator).

    python examples/embed.py exports/lyrn-edge.onnx [video.mp4 | camera index]

Replace ``read_joint_angles`` / ``send_joint_velocity`` with your robot's calls (e.g. ur_rtde's
``getActualQ`` / ``speedJ``). ``Policy.step`` never raises on bad input: it returns ``status="stopped"``
with zero velocity and a reason, so your loop stays in control.

Send ``cmd.qd`` as returned and pass the measured q: the policy's blocked-motion recovery compares the
two (an arm that does not follow its commands is lifted 6 cm, ``Command.reason`` says so). With the
placeholders below the arm never moves, so it reports a lift after about 0.5 s of tracking. If your
controller scales or filters the commands, build the policy with ``ControlConfig(stall_frames=0)``.
"""

import sys
import time

import numpy as np

from lyrn_runtime.camera import OpenCVCamera
from lyrn_runtime.policy import Policy


def read_joint_angles() -> np.ndarray:  # your robot: rtde_r.getActualQ()
    return np.array([np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])


def send_joint_velocity(qd: np.ndarray) -> None:  # your robot: rtde_c.speedJ(qd.tolist(), 8.0, 0.002)
    pass


def main(model: str, source: str = "0", seconds: float = 5.0) -> None:
    policy = Policy.load(model, threads=2)  # everything else (crop, grid, threshold, eta) is in the file
    camera = OpenCVCamera(source)
    t_end, last_t = time.monotonic() + seconds, None
    while time.monotonic() < t_end:
        frame, t = camera.read()
        if frame is None or t == last_t:  # no new frame: keep the previous command on the robot
            continue
        dt, last_t = (None if last_t is None else t - last_t), t
        cmd = policy.step(frame, read_joint_angles(), dt)
        send_joint_velocity(cmd.qd)  # (6,) rad/s, momentum + gain + velocity/acceleration clamps applied
        print(
            f"{cmd.status:9s} V={cmd.clf} cells={cmd.n_cells} clusters={cmd.clusters} "
            f"{1e3 * cmd.timings.get('total', 0):.1f} ms {cmd.reason}"
        )
        if cmd.status in ("converged", "stopped"):
            break  # converged: open the gripper inside the mug and lift; stopped: fix the input
    send_joint_velocity(np.zeros(6))
    camera.close()


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(*sys.argv[1:3])
