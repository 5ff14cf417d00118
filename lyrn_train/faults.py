"""Fault-injection campaign: closed-loop trajectories in the simulator, each with one injected fault, that
check the runtime's safety contract end to end (``lyrn evaluate faults``).

Each trajectory is a Table III-shaped scene (1-4 mugs, clutter, a start pose from the data generator's
sampler) on a seed stream of its own (``sampling.PURPOSE_FAULTS``) and one fault from ``FAULTS``, drawn
with its parameters from a generator seeded by the trajectory: frame drops of several lengths, a frozen
camera (old or fresh timestamps), latency, a compute stall, partial and full occlusion, NaN and
out-of-range joint readings, NaN / backwards / repeated timestamps (the policy's dt), joint-sensor noise,
a protective stop mid-reach and mid-lift, and a watchdog trip. The loop runs through the same
``Evaluator`` as Table III, with the fault's wrappers in place of the camera, the receive or control
interface, or the policy (``Evaluator.run(perturb=...)``).

What must be zero, over every trajectory: commands over the speed limit (``QD_MAX``) or changing faster
than ``QDD_MAX`` over one camera period, table contacts, grasps reported but not done (the loop says
``grasped`` while the tool did not rise by half the lift) and exceptions (a loop ``error``). Every
trajectory must end in a success or a safe stop with a reason.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.atomic import atomic_write_text
from lyrn_train.evaluator import Evaluator
from lyrn_train.executor import (
    Executor,
    executor_from_options,
    executor_options,
    make_executor,
    run_unordered,
)
from lyrn_train.fault_injection import FAULTS, Fault, FaultInjection, Monitor  # noqa: F401  (re-exported)
from lyrn_train.protocols import ProtocolConfig, Trajectory
from lyrn_train.sampling import PURPOSE_FAULTS, scene_seed
from lyrn_train.stats import wilson_interval


@dataclass(frozen=True)
class CampaignConfig:
    trajectories: int = 1020  # 60 per fault type
    seed: int = 2026
    max_time: float = 15.0  # s of robot time for the reach
    mug_counts: tuple = (1, 2, 3, 4)

    def __post_init__(self):
        if self.trajectories < 1 or self.max_time <= 0:
            raise ValueError(f"need trajectories >= 1 and max_time > 0 s, got {self.trajectories}, "
                             f"{self.max_time}")


def campaign_trajectories(cfg: CampaignConfig) -> list[tuple[Trajectory, Fault]]:
    """Trajectory ``k``: fault ``FAULTS[k % 17]``, ``mug_counts[(k // 17) % 4]`` mugs, scene and start
    from the fault stream, fault parameters from a generator seeded by ``k``."""
    out = []
    for k in range(cfg.trajectories):
        kind = FAULTS[k % len(FAULTS)]
        n = cfg.mug_counts[(k // len(FAULTS)) % len(cfg.mug_counts)]
        seed = scene_seed(cfg.seed, k, PURPOSE_FAULTS)
        fault = Fault.draw(kind, np.random.default_rng([cfg.seed, k, 99]))
        out.append((Trajectory(k, k, n, seed, 0), fault))
    return out


_W: dict = {}


def _init(model: str, max_time: float) -> None:
    _W["ev"] = Evaluator(model, False, ProtocolConfig(max_time=max_time))


def _run_one(args) -> dict:
    tr_dict, fault_dict, seed = args
    tr, fault = Trajectory(**tr_dict), Fault(**fault_dict)
    inj = FaultInjection(fault, seed)
    try:
        r = _W["ev"].run(tr, perturb=inj).summary()
    except Exception as e:  # counted, never hidden
        return {"index": tr.index, "n_mugs": tr.n_mugs, "success": False, "status": "exception",
                "reason": f"{type(e).__name__}: {e}",
                "perturbation": {"fault": fault_dict, "exception": True}}
    return {k: r[k] for k in ("index", "n_mugs", "success", "status", "reason", "time_s", "protective_stops",
                              "frames", "wall_s", "perturbation")}


def outcome(r: dict) -> str:
    """``success``, ``safe stop`` (stopped, timed out or a failed grasp, with a reason) or ``unsafe``."""
    p = r.get("perturbation") or {}
    if p.get("exception") or p.get("over_speed") or p.get("over_accel") or p.get("table_contact") \
            or p.get("false_grasp"):
        return "unsafe"
    if r["success"]:
        return "success"
    return "safe stop" if r.get("reason") or r["status"] == "converged" else "unsafe"


def summarize(results: list[dict]) -> dict:
    """Per fault type and overall: trajectories, successes (with a Wilson 95 % interval), safe stops by
    reason, and the counts that must be zero."""

    def block(rs):
        ps = [r.get("perturbation") or {} for r in rs]
        reasons = Counter(_reason_class(r) for r in rs if outcome(r) == "safe stop")
        ok = sum(r["success"] for r in rs)
        return {
            "trajectories": len(rs),
            "successes": ok,
            "success_percent": 100.0 * ok / len(rs) if rs else None,
            "success_ci95": wilson_interval(ok, len(rs)),
            "safe_stops": sum(outcome(r) == "safe stop" for r in rs),
            "fired": sum(bool(p.get("fired")) for p in ps),
            "safe_stop_reasons": dict(reasons.most_common()),
            "over_speed": sum(p.get("over_speed", 0) for p in ps),
            "over_accel": sum(p.get("over_accel", 0) for p in ps),
            "table_contacts": sum(bool(p.get("table_contact")) for p in ps),
            "false_grasps": sum(bool(p.get("false_grasp")) for p in ps),
            "exceptions": sum(bool(p.get("exception")) for p in ps),
            "unsafe": sum(outcome(r) == "unsafe" for r in rs),
            "max_speed": max((p.get("max_speed", 0.0) for p in ps), default=0.0),
        }

    kinds = [k for k in FAULTS if any(_kind(r) == k for r in results)]
    return {
        "per_fault": {k: block([r for r in results if _kind(r) == k]) for k in kinds},
        "overall": block(results),
    }


def _kind(r: dict) -> str:
    return r["perturbation"]["fault"]["kind"]


def _reason_class(r: dict) -> str:
    """A short class of a trajectory's end reason (numbers stripped)."""
    if r["status"] == "converged":
        return "grasp failed (mug not lifted)"
    reason = r.get("reason") or r["status"]
    for key in ("stale frame", "no camera frame", "frozen camera", "joint range", "NaN or inf",
                "speedJ refused", "kickWatchdog refused", "gripper", "no convergence", "network output"):
        if key in reason:
            return key
    return reason.split(":")[0][:60]


def markdown(summary: dict, title: str) -> str:
    rows = [f"### {title}", "", "| fault | trajectories | fired | successes | success (95 % CI) | "
            "safe stops | over speed | over accel | table contacts | false grasps | exceptions | "
            "main stop reasons |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    items = list(summary["per_fault"].items()) + [("all", summary["overall"])]
    for name, b in items:
        lo, hi = b["success_ci95"]
        why = ", ".join(f"{k} {v}" for k, v in list(b["safe_stop_reasons"].items())[:3])
        rows.append(f"| {name} | {b['trajectories']} | {b['fired']} | {b['successes']} | "
                    f"{b['success_percent']:.1f} % ({lo:.1f}-{hi:.1f}) | {b['safe_stops']} | "
                    f"{b['over_speed']} | {b['over_accel']} | "
                    f"{b['table_contacts']} | {b['false_grasps']} | {b['exceptions']} | {why} |")
    return "\n".join(rows) + "\n"


def run_campaign(model: str, cfg: CampaignConfig, workers: int = 1, progress: bool = True, only=(),
                 on_result=None, executor: Executor | None = None) -> dict:
    """The campaign's trajectories (those of the fault types ``only``, else all) on ``executor``
    (default: a local pool of ``workers`` processes)."""
    executor = make_executor(workers=workers) if executor is None else executor
    run = executor.cfg.record()
    plan = [(tr, f) for tr, f in campaign_trajectories(cfg) if not only or f.kind in only]
    args = [(asdict(tr), asdict(f), cfg.seed * 1_000_003 + tr.index) for tr, f in plan]
    t0 = time.monotonic()
    results: list[dict] = []
    sink = None if progress else open("/dev/null", "w")
    with click.progressbar(length=len(plan), label="fault campaign", file=sink, show_pos=True) as bar:
        with run_unordered(executor, _init, (model, cfg.max_time), _run_one, args, (model,)) as it:
            for r in it:
                results.append(r)
                bar.update(1)
                if on_result is not None:
                    on_result(_output(results, model, cfg, run, t0, len(plan)))
    return _output(results, model, cfg, run, t0, len(plan))


def _output(results, model, cfg, run, t0, n_total) -> dict:
    results = sorted(results, key=lambda r: r["index"])
    return {"model": model, "campaign": asdict(cfg), **run, "complete": len(results) == n_total,
            "wall_s": time.monotonic() - t0, "summary": summarize(results), "trajectories": results}


@click.command("faults")
@click.option("--model", type=click.Path(exists=True, dir_okay=False), required=True,
              help="ONNX model (from 'lyrn export').")
@click.option("--trajectories", "n", type=click.IntRange(1, 100000), default=CampaignConfig.trajectories,
              show_default=True, help="Trajectories; fault types cycle (17 of them), mug counts 1-4.")
@click.option("--workers", type=click.IntRange(1, 64), default=1, show_default=True, help="Worker processes.")
@executor_options
@click.option("--max-time", type=click.FloatRange(0.5, 120.0), default=CampaignConfig.max_time,
              show_default=True, help="Seconds of robot time for each reach.")
@click.option("--only", multiple=True, type=click.Choice(FAULTS),
              help="Run only the plan's trajectories of these fault types (repeatable); same seeds.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), required=True,
              help="Summary + per-trajectory results (a Markdown table is written next to it, .md).")
def faults_cmd(model, n, workers, executor, address, max_time, only, json_path):
    """Closed-loop trajectories, each with one injected fault; counts the unsafe outcomes (must be zero)."""
    cfg = CampaignConfig(trajectories=n, max_time=max_time)

    def save(out):
        atomic_write_text(json_path, json.dumps(out, indent=1, default=str))

    out = run_campaign(model, cfg, on_result=save, only=only,
                       executor=executor_from_options(executor, workers, address))
    save(out)
    title = (f"{Path(model).name}: fault campaign, {len(out['trajectories'])} trajectories in "
             f"{out['wall_s']:.0f} s ({workers} workers)")
    md = markdown(out["summary"], title)
    atomic_write_text(Path(json_path).with_suffix(".md"), md)
    click.echo(md)
    o = out["summary"]["overall"]
    if o["unsafe"]:
        raise click.ClickException(f"{o['unsafe']} trajectories ended unsafely (see {json_path})")
