"""Per-frame trace of one closed-loop trajectory, to see why it failed.

Reruns trajectory INDEX of a protocol (default ``dynamic``) and prints, every 25 frames (0.5 s): the
followed mug, V_hat against the true cLf value of that mug, |u_hat| against the cLf's |u| (max over
joints, rad/s), the command's max |qd|, the tcp's lateral and axial offset from the goal (m, goal frame),
the simulator's contact list and the blocked-motion recovery phase. It is how the card's "contact
stalls" were found. ControlConfig overrides go after the protocol, as ``lyrn evaluate``'s ``--control``:

    .venv/bin/python benchmarks/dynamic_trace.py exports/lyrn-edge.onnx 12 [dynamic|table3|dev|dev-dynamic] \
        [stall_frames=25 ...]

Closed loop is not bit-reproducible across runs (physics, threads): a rerun can end differently from
the evaluation it comes from.
"""

from __future__ import annotations

import sys

import numpy as np

from lyrn_runtime.kinematics import forward_kinematics
from lyrn_runtime.lyapunov import clf_control
from lyrn_runtime.policy import RECOVERY_REASON
from lyrn_train import closed_loop as cl


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        raise SystemExit(__doc__)
    model, idx = argv[0], int(argv[1])
    proto = argv[2] if len(argv) >= 3 and "=" not in argv[2] else "dynamic"
    control = cl.parse_control_overrides([a for a in argv[2:] if "=" in a]) or None
    rows: list[dict] = []
    ev = cl.Evaluator(model, False, cl.PROTOCOLS[proto], control=control)
    tcp = ev.policy.T_flange_tcp

    def on_frame(follow, cmd, k, q, t):
        sc = follow.scene
        row = {"t": round(sc.time, 2), "k": k, "status": cmd.status, "V_hat": cmd.clf,
               "qd": float(np.abs(cmd.qd).max()), "clusters": cmd.clusters}
        if k is not None:
            goal = sc.mug_goals()[k]
            V, u = clf_control(q, goal, tcp=tcp)
            T = forward_kinematics(q, tcp)
            e = goal[:3, :3].T @ (T[:3, 3] - goal[:3, 3])  # tcp in the goal frame, m
            row.update(V=float(V), u=float(np.abs(u).max()),
                       u_hat=None if cmd.u_hat is None else float(np.abs(cmd.u_hat).max()),
                       lateral=float(np.hypot(e[0], e[1])), axial=float(e[2]), contacts=sc.collisions())
        if cmd.reason.startswith(RECOVERY_REASON):
            row["recovery"] = cmd.reason[len(RECOVERY_REASON) + 2:]
        rows.append(row)

    r = ev.run(cl.trajectories(cl.PROTOCOLS[proto])[idx], on_frame=on_frame)
    print(f"trajectory {idx} ({proto}): success={r.success} status={r.status} error={r.pos_error_m} m, "
          f"{r.recoveries} recoveries")
    for row in rows[::25]:
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()})


if __name__ == "__main__":
    main(sys.argv[1:])
