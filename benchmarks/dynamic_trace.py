"""Per-frame trace of one closed-loop trajectory, to see why it failed.

Reruns trajectory INDEX of a protocol (default ``dynamic``) and prints, every 25 frames (0.5 s): the
followed mug, V_hat against the true cLf value of that mug, |u_hat| against the cLf's |u| (max over
joints, rad/s), the command's max |qd|, the tcp-goal distance (m) and the simulator's contact list. It is
how the card's "contact stalls" were found.

    .venv/bin/python benchmarks/dynamic_trace.py exports/lyrn-edge.onnx 12 [dynamic|table3|dev|dev-dynamic]

Closed loop is not bit-reproducible across runs (physics, threads): a rerun can end differently from
the evaluation it comes from.
"""

from __future__ import annotations

import sys

import numpy as np

from lyrn_runtime.kinematics import forward_kinematics
from lyrn_runtime.lyapunov import clf_control
from lyrn_train import closed_loop as cl


def main(argv: list[str]) -> None:
    if len(argv) not in (2, 3):
        raise SystemExit(__doc__)
    model, idx = argv[0], int(argv[1])
    proto = argv[2] if len(argv) == 3 else "dynamic"
    rows: list[dict] = []
    original = cl.FollowedInstance.of
    ev = cl.Evaluator(model, False, cl.PROTOCOLS[proto])
    tcp = ev.policy.T_flange_tcp

    def of(self, cmd):  # the evaluator's own per-frame identification, plus the trace
        k = original(self, cmd)
        sc = self.scene
        q = sc.get_q()
        row = {"t": round(sc.time, 2), "k": k, "status": cmd.status, "V_hat": cmd.clf,
               "qd": float(np.abs(cmd.qd).max()), "clusters": cmd.clusters}
        if k is not None:
            goal = sc.mug_goals()[k]
            V, u = clf_control(q, goal, tcp=tcp)
            T = forward_kinematics(q, tcp)
            row.update(V=float(V), u=float(np.abs(u).max()),
                       u_hat=None if cmd.u_hat is None else float(np.abs(cmd.u_hat).max()),
                       d=float(np.linalg.norm(T[:3, 3] - goal[:3, 3])), contacts=sc.collisions())
        rows.append(row)
        return k

    cl.FollowedInstance.of = of
    try:
        r = ev.run(cl.trajectories(cl.PROTOCOLS[proto])[idx])
    finally:
        cl.FollowedInstance.of = original
    print(f"trajectory {idx} ({proto}): success={r.success} status={r.status} error={r.pos_error_m} m")
    for row in rows[::25]:
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()})


if __name__ == "__main__":
    main(sys.argv[1:])
