"""One stage of a recipe run (``lyrn pipeline``): its folder, command line, digest and state, and
``run_stage``, which skips, resumes or runs it.

Each stage writes into ``DIR/<stage>/``: the command's outputs (``PRODUCTS``: a dataset folder, a
training run, ``model.onnx``, or ``result.json`` of an evaluation, with its ``.md`` where the command
writes one) and ``stage.json`` (the equivalent command line, the config digest, the inputs' digests,
wall time, a summary of the result).

Time: ``seconds`` is the stage's wall time summed over its attempts and ``cpu_s`` its CPU time (this
process and the worker processes it waited for; Ray actors are not counted), so that a stage run beside
other jobs, or resumed across interruptions, still states what it cost. ``attempts`` lists each attempt
(``started``, ``seconds``, ``cpu_s``, ``complete``); a running attempt's ``seconds`` is rewritten every
``HEARTBEAT_S``, so an attempt that was killed keeps its wall time up to its last minute (its ``cpu_s``
stays null).

Resume and skipping: a stage whose ``stage.json`` is complete, with the digest this recipe gives it,
and whose output exists, is skipped. An interrupted stage reruns in its folder (data generation and
DAgger resume their shards, training resumes from ``last.pt``). A stage whose folder holds another
digest is refused: change the recipe's stage name, or remove that folder and the stages after it.
The digest covers the command, its options except the execution settings (``EXECUTION_OPTIONS``: they
do not change what is made) and the digests of the stages it reads, so an edit reruns the stages that
depend on it and no others.
"""

from __future__ import annotations

import hashlib
import json
import resource
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import click

from lyrn_runtime.atomic import atomic_write_text
from lyrn_train.executor import ExecutorConfig
from lyrn_train.recipe import EXECUTION_OPTIONS, PRODUCTS, Recipe, RecipeError, Stage, _command

STAGE_FILE = "stage.json"
HEARTBEAT_S = 60.0  # s between rewrites of a running attempt's wall time


@dataclass(frozen=True)
class RunSettings:
    """What the pipeline command adds to the recipe's execution settings (None: the recipe's)."""

    workers: int | None = None
    device: str | None = None
    executor: str = ExecutorConfig.kind
    address: str | None = ExecutorConfig.address


#: training commands that continue from ``last.pt`` with ``--resume``
RESUMABLE = ("train", "pose train")

def stage_dir(out: Path, stage: Stage) -> Path:
    return out / stage.name


def primary_output(out: Path, stage: Stage) -> Path:
    primary = PRODUCTS[stage.run].primary
    return stage_dir(out, stage) if primary is None else stage_dir(out, stage) / primary


def _resolve(value, out: Path, recipe: Recipe):
    """``@STAGE[/FILE]`` -> the path it names; other values unchanged (lists element-wise)."""
    if isinstance(value, list):
        return [_resolve(v, out, recipe) for v in value]
    if isinstance(value, str) and value.startswith("@"):
        name, _, rel = value[1:].partition("/")
        stage = recipe.stage(name)
        return str(stage_dir(out, stage) / rel) if rel else str(primary_output(out, stage))
    return value


def effective_options(stage: Stage, recipe: Recipe, settings: RunSettings) -> dict:
    """The stage's options with the recipe's defaults and the run's settings where the command has them."""
    params = {p.name for p in _command(stage.run).params}
    opts = dict(stage.options)
    for k, v in recipe.defaults.items():
        if k in params and k not in opts:
            opts[k] = v
    given = {"workers": settings.workers, "device": settings.device}
    if settings.executor != ExecutorConfig.kind:
        given.update(executor=settings.executor, address=settings.address)
    for k, v in given.items():
        if v is not None and k in params:
            opts[k] = v
    return opts


def stage_digest(stage: Stage, digests: dict) -> str:
    """sha256 of the command, its options less ``EXECUTION_OPTIONS`` and the digests of the stages it
    reads (first 16 hex digits)."""
    what = {
        "run": stage.run,
        "options": {k: v for k, v in sorted(stage.options.items()) if k not in EXECUTION_OPTIONS},
        "inputs": {r: digests[r] for r in stage.refs()},
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:16]


def argv(stage: Stage, options: dict, out: Path, recipe: Recipe) -> list[str]:
    """The ``lyrn`` arguments of the stage (options, then positional arguments)."""
    params = {p.name: p for p in _command(stage.run).params}
    product, folder = PRODUCTS[stage.run], stage_dir(out, stage)
    opts = dict(options)
    opts[product.option] = str(folder if product.file is None else folder / product.file)
    for name, file in product.extra:
        opts[name] = str(folder / file)
    args, positional = stage.run.split(), []
    for name, value in opts.items():
        p, value = params[name], _resolve(value, out, recipe)
        if isinstance(p, click.Argument):
            positional += [str(v) for v in (value if isinstance(value, list) else [value])]
            continue
        flag = next((o for o in p.opts if o.startswith("--")), p.opts[0])
        args += _option_args(flag, p, value)
    return args + positional


def _option_args(flag: str, p: click.Option, value) -> list[str]:
    if p.is_flag:
        if not isinstance(value, bool):
            raise RecipeError(f"{flag} is a flag: give true or false, got {value!r}")
        return [flag] if value else []
    if isinstance(value, dict):
        value = [f"{k}={v}" for k, v in value.items()]
    if isinstance(value, list) and p.multiple:
        out = []
        for v in value:
            out += [flag, *map(str, v if isinstance(v, list) else [v])]
        return out
    if isinstance(value, list):
        return [flag, *map(str, value)]
    return [flag, str(value)]


def shell_line(args: list[str]) -> str:
    import shlex

    return "lyrn " + " ".join(shlex.quote(a) for a in args)


def _summary(stage: Stage, out: Path) -> dict | None:
    """A few numbers of what the stage made, for ``stage.json`` and ``pipeline.json``."""
    folder = stage_dir(out, stage)
    try:
        if stage.run in ("datagen", "dagger"):
            m = json.loads((folder / "manifest.json").read_text())
            return {"samples": m["counts"]["samples"], "shards": len(m["shards"])}
        if stage.run == "train":
            rows = [json.loads(ln) for ln in (folder / "log.jsonl").read_text().splitlines() if ln.strip()]
            best = [r for r in rows if r.get("best")][-1]
            return {"epochs": len(rows), "best_epoch": best["epoch"],
                    **{k: best["val"][k] for k in ("score", "V_mae", "u_mae", "diff_error")}}
        if stage.run == "export":
            return json.loads((folder / "export.json").read_text())
        if stage.run == "quantize":  # the int8 file's deviation from fp32 on the calibration states
            return json.loads((folder / "quantize.json").read_text())["max_abs_diff_vs_fp32"]
        r = json.loads((folder / "result.json").read_text())
        return (r.get("summary") or {}).get("overall") or {k: v for k, v in r.items() if isinstance(v, float)}
    except (OSError, KeyError, IndexError, ValueError, TypeError):
        return None


def stage_state(stage: Stage, out: Path, digest: str) -> str:
    """``done``, ``partial`` (begun with this digest), ``new`` or ``foreign`` (another digest, or files
    that no stage record explains)."""
    folder = stage_dir(out, stage)
    rec_path = folder / STAGE_FILE
    if not rec_path.exists():
        return "foreign" if folder.exists() and any(folder.iterdir()) else "new"
    rec = json.loads(rec_path.read_text())
    if rec.get("digest") != digest:
        return "foreign"
    return "done" if rec.get("complete") and primary_output(out, stage).exists() else "partial"


def run_stage(stage: Stage, recipe: Recipe, out: Path, settings: RunSettings, digests: dict) -> dict:
    """Run one stage (see the module doc for skipping and resuming); its pipeline.json row."""
    from lyrn_runtime.cli import main

    digest = stage_digest(stage, digests)
    folder = stage_dir(out, stage)
    state = stage_state(stage, out, digest)
    args = argv(stage, effective_options(stage, recipe, settings), out, recipe)
    row = {"stage": stage.name, "run": stage.run, "digest": digest, "command": shell_line(args)}
    if state == "foreign":
        raise RecipeError(
            f"{folder} holds another config of stage {stage.name!r} (or files no stage record explains): "
            f"rename the stage in the recipe, or remove {folder} and the stages after it"
        )
    if state == "done":
        rec = json.loads((folder / STAGE_FILE).read_text())
        return {**row, "status": "skipped", "seconds": rec.get("seconds"), "cpu_s": rec.get("cpu_s"),
                "result": rec.get("result")}
    if stage.run in RESUMABLE and (folder / "last.pt").exists():
        n = len(stage.run.split())  # the flag after the command's words ("pose train --resume ...")
        args = args[:n] + ["--resume"] + args[n:]
    earlier = _earlier_attempts(folder) if state == "partial" else []
    folder.mkdir(parents=True, exist_ok=True)
    attempt = {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "seconds": 0.0, "cpu_s": None,
               "complete": False}
    first_start = (earlier[0].get("started") if earlier else None) or attempt["started"]
    rec = {**row, "recipe": recipe.name, "inputs": {r: digests[r] for r in stage.refs()}, "argv": args,
           "complete": False, "started": first_start, "attempts": earlier + [attempt]}
    lock = threading.Lock()

    def write() -> None:
        with lock:
            rec["seconds"] = sum(a["seconds"] or 0.0 for a in rec["attempts"])
            atomic_write_text(folder / STAGE_FILE, json.dumps(rec, indent=1, default=str))

    write()
    click.echo(f"== stage {stage.name}: {shell_line(args)}", err=True)
    t0, cpu0 = time.monotonic(), cpu_seconds()
    stop = threading.Event()

    def heartbeat() -> None:
        while not stop.wait(HEARTBEAT_S):
            attempt["seconds"] = time.monotonic() - t0
            write()

    beat = threading.Thread(target=heartbeat, name=f"stage-{stage.name}-heartbeat", daemon=True)
    beat.start()
    try:
        main.main(args=args, prog_name="lyrn", standalone_mode=False)
    except click.ClickException as e:
        raise click.ClickException(f"stage {stage.name} failed: {e.format_message()}") from e
    finally:
        stop.set()
        beat.join()
        attempt.update(seconds=time.monotonic() - t0, cpu_s=cpu_seconds() - cpu0)
        write()
    attempt["complete"] = True
    cpu = [a["cpu_s"] for a in rec["attempts"]]
    rec.update(complete=True, cpu_s=None if None in cpu else sum(cpu), result=_summary(stage, out))
    write()
    return {**row, "status": "ran", "seconds": rec["seconds"], "cpu_s": rec["cpu_s"], "result": rec["result"]}


def cpu_seconds() -> float:
    """User + system CPU time (s) of this process and of the children it has waited for."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _earlier_attempts(folder: Path) -> list[dict]:
    """The attempts an interrupted stage record lists (a record from before attempts were kept: one
    attempt of unknown length)."""
    try:
        rec = json.loads((folder / STAGE_FILE).read_text())
    except (OSError, ValueError):
        return []
    attempts = rec.get("attempts")
    if isinstance(attempts, list):
        return [a for a in attempts if isinstance(a, dict)]
    return [{"started": rec.get("started"), "seconds": None, "cpu_s": None, "complete": False}]
