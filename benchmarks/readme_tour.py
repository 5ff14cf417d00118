"""Run the README's quick tour top to bottom, on a fresh clone, and time every command.

    python benchmarks/readme_tour.py                      # the commands as written, in a fresh clone of HEAD
    python benchmarks/readme_tour.py --scale smoke        # the smallest sizes (about 2 min on 2 cores)
    python benchmarks/readme_tour.py --json out/tour.json --keep

The tour is read from README.md's "Quick tour" code block (``tour_commands``), so the commands run are the
ones a user copies. ``--scale smoke`` shrinks only the sizes (scenes, epochs, trajectories, frames, robot
time: ``SMOKE``) so that every command, every option and every file one command hands the next is
exercised in minutes; the commands, their order and their paths stay the README's. Every command runs in
a ``git clone`` of the repository's HEAD (the tracked files a new user gets: the shipped models, no
datasets, no runs) with this Python environment's ``lyrn`` importing the clone's code (``PYTHONPATH``; the
C extension built in place), so an uncommitted change in this checkout does not leak in. The run stops at
the first failing command and prints its output; the exit status is 1 then.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import click

ROOT = Path(__file__).resolve().parents[1]

#: smoke-scale sizes: (command words, option, value); the option is replaced where the command has it and
#: added where it does not. Commands are matched on their leading words (``lyrn evaluate closed-loop``).
SMOKE: tuple = (
    (("sim", "grasp-check"), "--trials", "2"),
    (("datagen",), "--scenes", "10"),  # the smallest count with a validation split (val_every 10)
    (("train",), "--epochs", "1"),
    (("train",), "--max-samples-per-epoch", "64"),
    (("dagger",), "--scenes", "2"),
    (("dagger",), "--max-time", "2"),
    (("run",), "--max-time", "3"),
    (("evaluate", "closed-loop"), "--limit", "2"),
    (("evaluate", "suite"), "--limit", "1"),
    (("evaluate", "suite"), "--shifts", "colour"),
    (("evaluate", "faults"), "--trajectories", "2"),
    (("evaluate", "faults"), "--max-time", "3"),
    (("evaluate", "frames"), "--streams", "2"),
    (("evaluate", "frames"), "--steps", "5"),
    (("bench",), "--frames", "100"),
    (("calibrate",), "--views", "8"),
    (("calibrate",), "--table-views", "2"),
)


def tour_commands(readme: str) -> list[list[str]]:
    """The argument vectors of the ``lyrn`` commands in the first bash block of the README's "Quick tour"
    section (continuation lines joined, comments dropped)."""
    m = re.search(r"^## Quick tour\s*\n(?:(?!^## ).)*?^```bash\n(.*?)\n```", readme, re.S | re.M)
    if m is None:
        raise ValueError("README.md has no '## Quick tour' section with a ```bash block")
    text = m.group(1).replace("\\\n", " ")
    cmds = [shlex.split(line, comments=True) for line in text.splitlines()]
    cmds = [c for c in cmds if c]
    if not cmds or any(c[0] != "lyrn" for c in cmds):
        raise ValueError("every line of the quick tour must be a 'lyrn' command")
    return cmds


def _words(argv: list[str]) -> tuple:
    """The command words of ``argv``: ``lyrn evaluate closed-loop --x`` -> ``("evaluate", "closed-loop")``."""
    words = []
    for a in argv[1:]:
        if a.startswith("-"):
            break
        words.append(a)
    return tuple(words)


def set_option(argv: list[str], option: str, value: str) -> list[str]:
    """``argv`` with ``option`` set to ``value`` (replaced where present, else appended)."""
    out = list(argv)
    if option in out:
        out[out.index(option) + 1] = value
    else:
        out += [option, value]
    return out


def at_scale(argv: list[str], scale: str) -> list[str]:
    """``argv`` at ``scale``: ``written`` unchanged, ``smoke`` with the ``SMOKE`` sizes."""
    if scale == "written":
        return list(argv)
    words = _words(argv)
    for prefix, option, value in SMOKE:
        # "datagen" must not match "datagen inspect": the command's words equal the prefix exactly
        if words == prefix:
            argv = set_option(argv, option, value)
    return argv


def run_tour(cmds: list[list[str]], cwd: Path, lyrn: str, echo=click.echo, env: dict | None = None) -> list:
    """Run ``cmds`` in ``cwd`` (``lyrn`` replaced by the executable ``lyrn``; ``env`` the environment);
    one row per command run, stopping after the first failure."""
    rows = []
    for i, argv in enumerate(cmds):
        t0 = time.monotonic()
        p = subprocess.run([lyrn, *argv[1:]], cwd=cwd, capture_output=True, text=True, env=env)
        row = {"index": i, "command": shlex.join(argv), "returncode": p.returncode,
               "seconds": round(time.monotonic() - t0, 2)}
        rows.append(row)
        echo(f"[{i + 1:2d}/{len(cmds)}] {row['seconds']:7.1f} s  rc {p.returncode}  {row['command']}")
        if p.returncode != 0:
            row["output_tail"] = (p.stdout + p.stderr)[-4000:]
            echo(row["output_tail"], err=True)
            break
    return rows


@click.command()
@click.option("--scale", type=click.Choice(["written", "smoke"]), default="written", show_default=True,
              help="written: the README's commands as written; smoke: with the smallest sizes (SMOKE).")
@click.option("--workdir", type=click.Path(file_okay=False), default=None,
              help="Clone into this new folder [default: a temporary folder].")
@click.option("--keep", is_flag=True, help="Keep the clone (its out/, data/, runs/) after the run.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Write the per-command times here.")
def main(scale, workdir, keep, json_path):
    cmds = [at_scale(c, scale) for c in tour_commands((ROOT / "README.md").read_text())]
    lyrn = shutil.which("lyrn", path=str(Path(sys.executable).parent)) or shutil.which("lyrn")
    if lyrn is None:
        raise click.ClickException("no 'lyrn' executable beside this Python or on PATH: pip install -e .")
    base = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="lyrn-tour-"))
    clone = base / "lyrn" if workdir is None else base
    if clone.exists() and any(clone.iterdir()):
        raise click.UsageError(f"--workdir {clone} exists and is not empty: the tour needs a fresh clone")
    t0 = time.monotonic()
    subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=clone, capture_output=True,
                          text=True, check=True).stdout.strip()
    # the clone's code, not this checkout's (an editable install points at it): its C extension in place
    subprocess.run([sys.executable, "-c", "from setuptools import setup; setup()", "build_ext", "--inplace",
                    "-q"], cwd=clone, check=True, capture_output=True)
    env = {**os.environ, "PYTHONPATH": str(clone)}
    where = subprocess.run([sys.executable, "-c", "import lyrn_runtime; print(lyrn_runtime.__file__)"],
                           cwd=clone, env=env, capture_output=True, text=True, check=True).stdout.strip()
    if not Path(where).resolve().is_relative_to(clone.resolve()):
        raise click.ClickException(f"lyrn_runtime imports from {where}, not from the clone {clone}")
    click.echo(f"fresh clone of {head} in {clone} ({scale} scale, {len(cmds)} commands)")
    try:
        rows = run_tour(cmds, clone, lyrn, env=env)
    finally:
        if not keep:
            shutil.rmtree(base if workdir is None else clone, ignore_errors=True)
    total = time.monotonic() - t0
    ok = len(rows) == len(cmds) and all(r["returncode"] == 0 for r in rows)
    done = "all" if ok else "stopped after"
    click.echo(f"{done} {len(rows)} of {len(cmds)} commands in {total / 60:.1f} min")
    if json_path:
        from lyrn_runtime.atomic import atomic_write_text

        atomic_write_text(json_path, json.dumps(
            {"commit": head, "scale": scale, "ok": ok, "seconds": round(total, 1), "commands": rows},
            indent=1))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
