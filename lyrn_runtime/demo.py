"""``python -m lyrn_runtime.demo`` (``make demo``): one simulated grasp with the shipped model, or the oracle.

Uses ``exports/lyrn-edge.onnx`` when it exists, else says so and runs ``--oracle``; writes
``out/demo.mp4`` and ``out/demo.json`` and prints the one-line summary.
"""

from __future__ import annotations

import sys
from pathlib import Path

MODEL = Path("exports/lyrn-edge.onnx")


def main(argv: list[str] | None = None) -> int:
    from lyrn_runtime.run import run_cmd

    args = ["--sim", "--mugs", "3", "--seed", "0", "--video", "out/demo.mp4", "--json", "out/demo.json"]
    if MODEL.exists():
        args += ["--model", str(MODEL)]
    else:
        print(f"{MODEL} not found (no trained model shipped yet): running the ground-truth --oracle instead")
        args += ["--oracle"]
    Path("out").mkdir(exist_ok=True)
    return run_cmd.main(args + list(argv or []), standalone_mode=False) or 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
