"""``lyrn bench --compare``: onnxruntime settings of the policy against its defaults, in one interleaved run.

A setting is ``field=value[,field=value]`` over the fields of ``policy.OrtOptions`` and ``threads``
(``spinning=false``, ``feed=binding``, ``threads=1``, ``pin_threads=true,spinning=false``); ``standard``
stands for every single-field change from the defaults. ``model=PATH`` (alone or with other fields, a path
without commas) times another ONNX file under those options: an int8 variant against its float source, or
one network against another. Each setting gets its own ``Policy``; all step the same frames in interleaved
blocks (``interleave.interleaved``), so each setting's p50 / p99 over the default's is a ratio measured
under the same load, next to the share of its steps that the scheduler preempted. The 1-minute load
average is reported with them: absolute times on a loaded machine are not the machine's figures, the
ratios are the finding.
"""

from __future__ import annotations

import os
import resource
import time
from dataclasses import asdict, fields, replace

import numpy as np

from lyrn_runtime.interleave import InterleaveConfig, interleaved, pct_ms, ratio

BASELINE = "default"
STANDARD = "standard"
#: the setting field that names another model file
MODEL_FIELD = "model"
#: the value ``standard`` tries for each integer field at its default (a short spin window, a backoff, a
#: dynamic block base)
PROBES = {"spin_us": (-1, 200), "spin_backoff": (1, 8), "block_base": (0, 4)}
#: the per-step durations compared (``Command.timings`` keys, and the whole step)
KEYS = ("end_to_end", "inference")


def _parse_value(name: str, text: str, default):
    t = text.strip().lower()
    if isinstance(default, bool):
        if t not in ("true", "false", "1", "0", "on", "off"):
            raise ValueError(f"{name} takes true or false, got {text!r}")
        return t in ("true", "1", "on")
    if isinstance(default, int):
        return int(t)
    return type(default)(t)  # an Enum field such as feed


def split_model(spec: str) -> tuple[str, str | None]:
    """``"model=PATH[,field=value...]"`` -> (the other fields joined by commas, PATH); ``(spec, None)``
    when the setting names no model. A model given twice or an empty path raises ``ValueError``."""
    rest, model = [], None
    for part in spec.split(","):
        name, sep, text = part.partition("=")
        if sep and name.strip() == MODEL_FIELD:
            if model is not None:
                raise ValueError(f"setting {spec!r}: {MODEL_FIELD} is given twice")
            if not text.strip():
                raise ValueError(f"setting {spec!r}: {MODEL_FIELD}= needs an ONNX file")
            model = text.strip()
        else:
            rest.append(part)
    return ",".join(rest), model


def resolve_setting(spec: str, threads: int, model):
    """A setting -> ``(threads, OrtOptions, model file)``: ``model`` unless the setting names another
    (``model=PATH``, which must be a file)."""
    from pathlib import Path

    from lyrn_runtime.policy import OrtOptions

    rest, other = split_model(spec)
    if other is not None and not Path(other).is_file():
        raise ValueError(f"setting {spec!r}: no file {other}")
    t, o = parse_setting(rest, threads) if rest.strip() else (threads, OrtOptions())
    return t, o, other if other is not None else model


def parse_setting(spec: str, threads: int):
    """``"field=value[,field=value]"`` -> ``(threads, OrtOptions)``; unknown fields or values raise
    ``ValueError`` naming the known ones."""
    from lyrn_runtime.policy import OrtOptions

    base = OrtOptions()
    known = {f.name for f in fields(OrtOptions)}
    changes = {}
    for part in spec.split(","):
        name, sep, text = part.partition("=")
        name = name.strip()
        if not sep or (name not in known and name != "threads"):
            raise ValueError(f"setting {spec!r}: expected field=value with a field among "
                             f"{sorted(known | {'threads'})}")
        if name == "threads":
            threads = int(text)
            if threads < 1:
                raise ValueError(f"setting {spec!r}: threads must be >= 1")
        else:
            changes[name] = _parse_value(name, text, getattr(base, name))
    return threads, replace(base, **changes)


def standard_settings(threads: int) -> list[str]:
    """Every single-field change from ``OrtOptions()`` (and 1 thread when ``threads`` > 1)."""
    from lyrn_runtime.policy import Feed, OrtOptions

    out = []
    for f in fields(OrtOptions):
        v = getattr(OrtOptions(), f.name)
        if isinstance(v, bool):
            out.append(f"{f.name}={str(not v).lower()}")
        elif isinstance(v, Feed):
            out += [f"{f.name}={x.value}" for x in Feed if x != v]
        elif f.name in PROBES:
            default, probe = PROBES[f.name]
            out.append(f"{f.name}={probe if v == default else default}")
    return out + (["threads=1"] if threads > 1 else [])


def expand(specs, threads: int) -> list[str]:
    """The settings named on the command line, ``standard`` expanded, duplicates dropped, in order."""
    out: list[str] = []
    for s in specs:
        for x in (standard_settings(threads) if s == STANDARD else [s]):
            if x not in out and x != BASELINE:
                out.append(x)
    return out


def run_compare(model, specs, imgs: list, qs: np.ndarray, threads: int, frames: int,
                cfg: InterleaveConfig = InterleaveConfig()) -> dict:
    """Step ``model`` on ``imgs`` / ``qs`` under the default options and each setting of ``specs`` (after
    ``expand``), ``frames`` timed steps per setting in ``cfg.blocks`` interleaved blocks."""
    from lyrn_runtime.policy import OrtOptions, Policy

    settings = {BASELINE: (threads, OrtOptions(), model)}
    for s in expand(specs, threads):
        settings[s] = resolve_setting(s, threads, model)
    policies = {n: Policy.load(m, threads=t, ort_options=o) for n, (t, o, m) in settings.items()}

    def stepper(policy):
        def step(i: int) -> dict:
            c0 = resource.getrusage(resource.RUSAGE_SELF).ru_nivcsw
            t = time.perf_counter()
            cmd = policy.step(imgs[i % len(imgs)], qs[i % len(qs)])
            return {"end_to_end": time.perf_counter() - t, "inference": cmd.timings.get("inference", 0.0),
                    "preempted": float(resource.getrusage(resource.RUSAGE_SELF).ru_nivcsw > c0)}
        return step

    per_block = max(1, frames // cfg.blocks)
    times, load = interleaved({n: stepper(p) for n, p in policies.items()}, per_block, cfg)
    rows = {}
    for n, (t, o, m) in settings.items():
        row = {"threads": t, "model": str(m),
               "options": {k: getattr(v, "value", v) for k, v in asdict(o).items()},
               **{k: pct_ms(times[n][k]) for k in KEYS},
               "preempted_steps": float(np.mean(np.concatenate(times[n]["preempted"])))}
        if n != BASELINE:
            row["ratio"] = {k: ratio(times[BASELINE][k], times[n][k], cfg) for k in KEYS}
        rows[n] = row
    return {"baseline": BASELINE, "blocks": cfg.blocks, "frames_per_block": per_block,
            "period_ms": 1e3 * cfg.period, "interval": cfg.level, "load_1min": load,
            "cpus": len(os.sched_getaffinity(0)), "settings": rows}


def format_compare(res: dict) -> str:
    """The comparison table: per setting, p50 / p99 (ms) of the step and of inference, and the step's
    p50 / p99 over the default's with their intervals."""
    ld = res["load_1min"]
    pace = "back to back" if res["period_ms"] == 0 else f"one step every {res['period_ms']:g} ms"
    lvl = f"{100 * res['interval']:.0f}%"
    lines = [
        f"interleaved comparison: {res['blocks']} blocks x {res['frames_per_block']} steps per setting, "
        f"{pace}; load (1 min) {ld['min']:.2f}-{ld['max']:.2f} on {res['cpus']} CPUs",
        f"{'setting':34s} {'step p50':>8s} {'step p99':>8s} {'inf p50':>8s} {'inf p99':>8s} {'preempt':>7s}"
        f"   {'p50 ratio [' + lvl + ']':>20s}   {'p99 ratio [' + lvl + ']':>20s}"
        f"   {'inf p50 ratio [' + lvl + ']':>24s}",
    ]
    for n, r in res["settings"].items():
        e, i = r["end_to_end"], r["inference"]
        cells = (f"{n:34s} {e['p50']:8.3f} {e['p99']:8.3f} {i['p50']:8.3f} {i['p99']:8.3f} "
                 f"{100 * r['preempted_steps']:6.0f}%")
        if "ratio" in r:
            x = r["ratio"]["end_to_end"]
            y = r["ratio"]["inference"]["p50"]
            cells += "".join(f"   {x[q]['ratio']:5.2f} [{x[q]['lo']:5.2f}, {x[q]['hi']:5.2f}]  "
                             for q in ("p50", "p99"))
            cells += f"       {y['ratio']:5.2f} [{y['lo']:5.2f}, {y['hi']:5.2f}]"
        lines.append(cells.rstrip())
    lines.append("ratios < 1: faster than the default; preempt: steps with an involuntary context switch; "
                 "absolute times depend on the load shown")
    return "\n".join(lines)
