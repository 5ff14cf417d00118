"""Does a runtime change alter what the policy commands? Record the inputs of closed-loop trajectories, then
replay them through ``Policy.step`` of two source trees and compare the commands.

    python benchmarks/replay_compare.py record --protocol dynamic --index 1 11 -o out/replay/rec.npz
    git worktree add /tmp/old <commit>        # the other tree (copy its lyrn_runtime/_ap*.so if built)
    python benchmarks/replay_compare.py compare out/replay/rec.npz --tree /tmp/old --tree .

``record`` runs the trajectories through the ``Evaluator`` and saves every frame, q and dt the policy
received (dt NaN marks a trajectory's first frame, where the loop resets the policy). ``compare`` replays
them in a fresh interpreter per tree (``PYTHONPATH=<tree>``) and prints the largest |qd| difference and
the share of equal statuses: a change that only refuses bad input replays normal input identically.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPLAY = """
import sys, numpy as np
from lyrn_runtime.policy import Policy
d = np.load(sys.argv[1])
pol = Policy.load(sys.argv[2], threads=1)
qd, st = [], []
for f, q, dt in zip(d["frames"], d["q"], d["dt"]):
    if np.isnan(dt):
        pol.reset()
    c = pol.step(f, q, None if np.isnan(dt) else float(dt))
    qd.append(c.qd)
    st.append(str(c.status))
np.savez(sys.argv[3], qd=np.array(qd), status=np.array(st))
"""


def record(protocol: str, indices: list[int], model: str, out: str) -> None:
    from lyrn_train.closed_loop import PROTOCOLS, Evaluator, trajectories

    p = PROTOCOLS[protocol]
    trs = trajectories(p)
    ev = Evaluator(model, False, p, threads=1)
    frames, qs, dts = [], [], []
    step = ev.policy.step

    def recording(frame, q, dt=None):
        frames.append(np.array(frame))
        qs.append(np.array(q, float))
        dts.append(np.nan if dt is None else float(dt))
        return step(frame, q, dt)

    ev.policy.step = recording
    for i in indices:
        r = ev.run(trs[i])
        print(f"trajectory {i}: {r.status} success={r.success} frames={r.frames}")
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, frames=np.array(frames), q=np.array(qs), dt=np.array(dts))
    print(f"{len(frames)} frames -> {out}")


def compare(rec: str, trees: list[str], model: str) -> None:
    outs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, tree in enumerate(trees):
            path = str(Path(tmp) / f"{k}.npz")
            env = {"PYTHONPATH": str(Path(tree).resolve()), "PATH": "/usr/bin:/bin"}
            subprocess.run([sys.executable, "-c", REPLAY, rec, model, path], check=True, env=env,
                           cwd=tmp)
            outs.append(dict(np.load(path)))
    a, b = outs[0], outs[1]
    print(f"{len(a['qd'])} frames: max |qd difference| {np.abs(a['qd'] - b['qd']).max():.3g} rad/s, "
          f"equal statuses {100 * np.mean(a['status'] == b['status']):.1f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("--protocol", default="dynamic")
    r.add_argument("--index", type=int, nargs="+", default=[1, 11])
    r.add_argument("--model", default="exports/lyrn-edge.onnx")
    r.add_argument("-o", "--output", default="out/replay/rec.npz")
    c = sub.add_parser("compare")
    c.add_argument("recording")
    c.add_argument("--tree", action="append", required=True, help="a source tree (twice)")
    c.add_argument("--model", default=str(Path("exports/lyrn-edge.onnx").resolve()))
    args = ap.parse_args()
    if args.cmd == "record":
        record(args.protocol, args.index, args.model, args.output)
    else:
        if len(args.tree) != 2:
            ap.error("give --tree twice")
        compare(str(Path(args.recording).resolve()), args.tree, args.model)


if __name__ == "__main__":
    main()
