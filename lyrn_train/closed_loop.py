"""``lyrn evaluate closed-loop``: run a protocol's trajectories (``lyrn_train.protocols``) through the
``Evaluator`` (``lyrn_train.evaluator``) in a pool of workers, keep the JSON current after every trajectory
and write the tables (``lyrn_train.report``). The names of those modules are re-exported here.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.atomic import atomic_write_text
from lyrn_runtime.control import ControlConfig, parse_overrides
from lyrn_runtime.model_meta import content_sha256
from lyrn_runtime.precision import PRECISIONS, PrecisionError
from lyrn_runtime.precision import variant as precision_variant
from lyrn_train.evaluator import (  # noqa: F401  (re-exported)
    MRE_EPS,
    Episode,
    Evaluator,
    FollowedInstance,
    TrajectoryResult,
    majority_owner,
)
from lyrn_train.executor import (
    Executor,
    executor_from_options,
    executor_options,
    make_executor,
    run_unordered,
)
from lyrn_train.protocols import (  # noqa: F401
    MAX_REDRAWS,
    PROTOCOLS,
    ProtocolConfig,
    Trajectory,
    distractor_boxes,
    free_spot,
    move_plans,
    mug_footprint,
    plan_spots,
    planned_move,
    scene_factory_for,
    spot_clear,
    trajectories,
)
from lyrn_train.report import aggregate, markdown_table  # noqa: F401
from lyrn_train.sampling import (
    PURPOSE_SHIFTS,
)

_W: dict = {}


def _init(model, oracle, protocol_dict, threads, u_source, control):
    protocol = ProtocolConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in protocol_dict.items()})
    _W["ev"] = Evaluator(model, oracle, protocol, threads, u_source, control)


def _run_one(tr_dict) -> dict:
    return _W["ev"].run(Trajectory(**tr_dict)).summary()


def evaluate_closed_loop(
    model: str | None,
    oracle: bool,
    protocol: ProtocolConfig,
    workers: int = 1,
    limit: int | None = None,
    progress: bool = True,
    u_source: str = "network",
    on_result=None,
    control: dict | None = None,
    executor: Executor | None = None,
    reuse: list[dict] | None = None,
) -> dict:
    """Run the protocol's trajectories (the first ``limit``) on ``executor`` (default: a local pool of
    ``workers`` processes); ``on_result(partial_output)`` is called after each trajectory with the output
    so far (the command uses it to keep the JSON file current). ``control``: ``ControlConfig`` field
    overrides for the network policy (the oracle keeps its own). ``reuse``: per-trajectory results of an
    earlier run of the same evaluation (``resume_mismatches`` checks that it is); the trajectories they
    cover are not run again (runs are deterministic, so a rerun gives the same result)."""
    executor = make_executor(workers=workers) if executor is None else executor
    run = executor.cfg.record()
    if control and not oracle:
        ControlConfig(**control)  # fail here, with the field's message, not inside a worker
    trs = trajectories(protocol)
    if limit is not None:
        trs = trs[:limit]
    done = _reusable(trs, reuse or [])
    n_total = len(trs)
    trs = [t for t in trs if t.index not in done]
    identity = _identity(protocol, oracle, model, u_source, control)
    run = {**run, "reused": len(done)}
    args = (model, oracle, asdict(protocol), 1, u_source, control)
    t0 = time.monotonic()
    results = list(done.values())
    sink = None if progress else open("/dev/null", "w")
    label = protocol.name if protocol.shift is None else f"{protocol.name}, shift {protocol.shift}"
    if done and progress:
        click.echo(f"resuming: {len(done)} of {n_total} trajectories reused, {len(trs)} to run", err=True)
    if not trs:  # everything reused: no worker to start
        return _output(results, identity, model, limit, run, t0, n_total, control)
    with click.progressbar(length=len(trs), label=f"closed loop ({label})", file=sink, show_pos=True) as bar:
        files = () if model is None else (model,)
        with run_unordered(executor, _init, args, _run_one, [asdict(t) for t in trs], files) as it:
            quiet_tty = progress and not sys.stdout.isatty()
            for r in it:
                results.append(r)
                bar.update(1)
                if on_result is not None:
                    on_result(_output(results, identity, model, limit, run, t0, n_total, control))
                if quiet_tty:  # a log file gets one line per trajectory instead of a progress bar
                    ok = sum(x["success"] for x in results)
                    gss = 100 * ok / len(results)
                    print(f"[{len(results)}/{n_total}] #{r['index']} mugs {r['n_mugs']} {r['status']} "
                          f"success={r['success']} t={r['time_s']:.1f}s  running GSS {gss:.1f}%", flush=True)
    return _output(results, identity, model, limit, run, t0, n_total, control)


def same_trajectory(a: dict, b: dict) -> bool:
    """Two records (results, or a ``Trajectory`` as a dict) of one trajectory: the same scene, start and
    mug count, and the same scene seed where both record it (older results do not)."""
    if (a.get("scene"), a.get("start"), a.get("n_mugs")) != (b.get("scene"), b.get("start"), b.get("n_mugs")):
        return False
    return a.get("scene_seed") is None or b.get("scene_seed") is None or int(a["scene_seed"]) == int(
        b["scene_seed"])


def _reusable(trs: list[Trajectory], reuse: list[dict]) -> dict[int, dict]:
    """The results in ``reuse`` that belong to one of ``trs`` (same index and ``same_trajectory``), by
    trajectory index."""
    by_index = {t.index: asdict(t) for t in trs}
    return {r["index"]: r for r in reuse
            if r.get("index") in by_index and same_trajectory(r, by_index[r["index"]])}


#: what must match for results to be reused (the shift's parameters, with its seed stream under this protocol;
#: the model by ``model_file.content_sha256``: its graph, weights and metadata, not its header)
RESUME_KEYS = ("protocol", "shift", "mode", "model_content_sha256", "u_source", "control")


def resume_mismatches(previous: dict, current: dict) -> list[str]:
    """Why the results in ``previous`` (an earlier output) cannot stand in for a run described by
    ``current`` (this run's output header): one line per differing field of ``RESUME_KEYS``; empty when
    they can. A missing ``model_content_sha256`` counts as different: the model must be known. Of a
    shift's seed streams (``purposes``) only this protocol's counts: adding a stream for another
    protocol changes no scene of this one."""
    out = []
    name = (current.get("protocol") or {}).get("name")
    for k in RESUME_KEYS:
        a, b = previous.get(k), current.get(k)
        if k == "shift":
            a, b = _stream_of(a, name), _stream_of(b, name)
        if a != b or (k == "model_content_sha256" and current.get("mode") == "network" and not a):
            out.append(f"{k}: {_short(a)} in the file, {_short(b)} in this run")
    return out


def _stream_of(shift: dict | None, protocol_name: str | None) -> dict | None:
    if not isinstance(shift, dict):
        return shift
    return {**shift, "purposes": (shift.get("purposes") or {}).get(protocol_name)}


def _short(v) -> str:
    s = json.dumps(v, sort_keys=True, default=str)
    return s if len(s) <= 80 else s[:77] + "..."


def _resume_from(json_path, model, oracle, protocol, u_source, control, limit=None,
                 what: str = "--resume") -> list[dict]:
    """The per-trajectory results of ``json_path`` that this run may reuse (none if the file does not
    exist). A file that is unreadable, describes another evaluation, or holds trajectories past
    ``limit`` (a rerun would drop them) is a usage error, its message starting with ``what``."""
    path = Path(json_path)
    if not path.exists():
        return []
    try:
        previous = json.loads(path.read_text())
        reuse = previous["trajectories"]
        if not isinstance(previous, dict) or not isinstance(reuse, list) or not all(
                isinstance(r, dict) and isinstance(r.get("index"), int) for r in reuse):
            raise TypeError("'trajectories' is not a list of results with an index")
        # JSON round trip: tuples in the protocol become lists, as in the file
        current = json.loads(json.dumps(_identity(protocol, oracle, model, u_source, control)))
        bad = resume_mismatches(previous, current) + host_mismatches(previous.get("host"))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise click.UsageError(f"{what}: {path} is not an evaluation's JSON ({e})") from None
    if bad:
        raise click.UsageError(f"{what}: {path} is another evaluation: " + "; ".join(bad))
    if limit is not None:
        beyond = sorted(r["index"] for r in reuse if r["index"] >= limit)
        if beyond:
            raise click.UsageError(
                f"{what}: {path} holds {len(beyond)} trajectories past --limit {limit} (up to index "
                f"{beyond[-1]}); resuming would drop them: give --limit {beyond[-1] + 1} or more, or another "
                "--json")
    return reuse


def _control_dict(control: dict | None) -> dict:
    """The network policy's effective ``ControlConfig`` (defaults plus overrides), JSON-ready."""
    d = asdict(ControlConfig(**(control or {})))
    return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in d.items()}


def _shift_record(protocol: ProtocolConfig) -> dict | None:
    """The JSON's ``shift``: the shift's name, description and parameters, or None."""
    if protocol.shift is None:
        return None
    from lyrn_train.shifts import get_shift

    return get_shift(protocol.shift).record()


def _identity(protocol, oracle, model, u_source, control) -> dict:
    """What an evaluation is, as its output records it (``RESUME_KEYS``): protocol, shift, mode, the
    model's ``content_sha256``, u source and the effective control settings."""
    return {
        "protocol": asdict(protocol),
        "shift": _shift_record(protocol),
        "mode": "oracle" if oracle else "network",
        "model_content_sha256": None if model is None or oracle else content_sha256(model),
        "u_source": None if oracle else u_source,
        "control": None if oracle else _control_dict(control),
    }


HOST_PACKAGES = ("onnxruntime", "numpy", "pybullet", "opencv-python-headless", "scipy")


@lru_cache(maxsize=1)
def host_record() -> dict:
    """The machine and numeric packages this process measures on (the pool's workers are its children):
    outcomes are bit-reproducible on one machine, not across machines, whose CPUs give onnxruntime other
    kernels (the first 80 table3 trajectories of one model and code differ in 12 frame counts between an
    AVX-512 and an earlier host; ``docs/experiments.md``, 2026-12-25)."""
    import platform
    from importlib import metadata

    from lyrn_runtime.bench import cpu_int8

    def version(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    cpu = cpu_int8()
    return {"cpu": cpu["model"], "int8_dot": cpu["int8_dot"], "python": platform.python_version(),
            **{name: version(name) for name in HOST_PACKAGES}}


#: what a resumed run must share with the file's (``host_record``): the outcomes depend on them
HOST_RESUME_KEYS = ("cpu", "int8_dot", "onnxruntime", "numpy", "pybullet")


def host_mismatches(previous: dict | None) -> list[str]:
    """Why a file measured on the host ``previous`` (its ``host`` record; None for a file without one)
    cannot be resumed here: one line per differing ``HOST_RESUME_KEYS`` field."""
    if not isinstance(previous, dict):
        return []
    here = host_record()
    return [f"host {k}: {previous.get(k)!r} in the file, {here[k]!r} here" for k in HOST_RESUME_KEYS
            if previous.get(k) != here[k]]


def _output(results, identity, model, limit, run, t0, n_total, control=None) -> dict:
    results = sorted(results, key=lambda r: r["index"])
    return {
        **identity,
        "model": model,
        "limit": limit,
        "host": dict(host_record()),
        "control_overrides": None if identity["mode"] == "oracle" else dict(control or {}),
        **run,  # executor, workers, address, reused
        "complete": len(results) == n_total,
        "wall_s": time.monotonic() - t0,
        "summary": aggregate(results),
        "trajectories": results,
    }


def parse_control_overrides(items) -> dict:
    """``control.parse_overrides``, checked against ``ControlConfig``'s names and ranges; either error as a
    usage error, before any simulator or worker starts."""
    try:
        control = parse_overrides(items)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    try:
        ControlConfig(**control)
    except (TypeError, ValueError) as e:
        raise click.UsageError(f"--control: {e}") from None
    return control


@click.command("closed-loop")
@click.option(
    "--model", type=click.Path(exists=True, dir_okay=False), help="ONNX model (from 'lyrn export')."
)
@click.option("--oracle", is_flag=True, help="Run the ground-truth cLf controller instead of a model.")
@click.option(
    "--protocol",
    type=click.Choice(sorted(PROTOCOLS)),
    default="table3",
    show_default=True,
    help="table3: 40 scenes x 10 starts; dynamic: 40 trajectories with a mug moved mid-reach; dev: 40 other "
    "scenes x 2 starts, for tuning settings; dev-dynamic: dynamic on other scenes, for tuning.",
)
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes.")
@executor_options
@click.option(
    "--u-source",
    type=click.Choice(["network", "gradient", "blend"]),
    default="network",
    show_default=True,
    help="Policy's u: the network's u head (paper), eq. 5 on the q-gradient of the predicted V, "
    "or their mean.",
)
@click.option(
    "--limit", type=int, default=None, help="Run only the first N trajectories (balanced over counts)."
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Summary + per-trajectory results; a Markdown table is written next to it (.md) "
    "[default: out/<protocol>[-<shift>].json].",
)
@click.option("--v-converged", type=float, default=None,
              help="Override the network policy's threshold on predicted V for convergence "
              "(default: ControlConfig's); shorthand for --control v_converged=X.")
@click.option("--control", "control_kv", multiple=True, metavar="FIELD=VALUE",
              help="Override a ControlConfig field of the network policy, e.g. --control v_settle=1e-3 "
              "(repeatable; numbers only).")
@click.option("--shift", "shift_name", type=click.Choice(sorted(PURPOSE_SHIFTS)), default=None,
              help="Run the protocol under a distribution shift of lyrn_train.shifts, on scenes of its own "
              "(table3 / dynamic: reported; dev / dev-dynamic: for choosing): colour, lookalikes, light, "
              "camera-error (1.5 deg, 1 cm), occlusion (up to 25 % of the crop), far, packed (4 mugs), "
              "joint-noise (0.02 rad per joint reading), empty "
              "(no mug: success = no motion; not the dynamic shapes).")
@click.option("--resume", is_flag=True,
              help="Reuse the trajectories already in --json (an interrupted run, or a shorter --limit) "
              "when the file's protocol, shift stream, model content (model_content_sha256), u source and "
              "control settings are this run's; refused otherwise.")
@click.option("--precision", type=click.Choice(PRECISIONS), default="fp32", show_default=True,
              help="int8: run MODEL-int8.onnx beside --model (lyrn quantize), checked to be made from it.")
def closed_loop_cmd(model, oracle, protocol, workers, executor, address, limit, u_source, json_path,
                    v_converged, control_kv, shift_name, resume, precision):
    """Closed-loop reach-and-grasp evaluation in the simulator (paper Table III protocol)."""
    if not oracle and not model:
        raise click.UsageError("give --model PATH or --oracle")
    if precision != "fp32":
        if oracle:
            raise click.UsageError("--precision is for a model, not --oracle")
        try:
            model = str(precision_variant(model, precision))
        except PrecisionError as e:
            raise click.UsageError(f"--precision: {e}") from None
    json_path = json_path or str(Path("out") / f"{protocol}{'-' + shift_name if shift_name else ''}.json")
    cfg = PROTOCOLS[protocol]
    if shift_name is not None:
        from lyrn_train.shifts import get_shift

        try:
            cfg = get_shift(shift_name).protocol(cfg)
        except ValueError as e:
            raise click.UsageError(f"--shift: {e}") from None
    if limit is not None and limit < 1:
        raise click.UsageError("--limit must be >= 1")
    shorthand = () if v_converged is None else (f"v_converged={float(v_converged)!r}",)
    control = parse_control_overrides((*control_kv, *shorthand))  # checked before any worker starts
    reuse = _resume_from(json_path, model, oracle, cfg, u_source, control, limit) if resume else None

    def save(out):  # after every trajectory: an interrupted run keeps what it measured
        atomic_write_text(json_path, json.dumps(out, indent=1))

    out = evaluate_closed_loop(
        model, oracle, cfg, limit=limit, u_source=u_source, on_result=save, control=control,
        executor=executor_from_options(executor, workers, address), reuse=reuse,
    )
    save(out)
    name = "oracle" if oracle else Path(model).name
    shift = "" if out["shift"] is None else f", shift {shift_name} ({out['shift']['description']})"
    title = f"{name}: protocol {protocol}{shift}, {len(out['trajectories'])} trajectories"
    md = markdown_table(out["summary"], title)
    atomic_write_text(Path(json_path).with_suffix(".md"), md)
    click.echo(md)
    o = out["summary"]["overall"]
    reused = f" ({out['reused']} reused)" if out.get("reused") else ""
    click.echo(f"GSS {o['GSS_percent']:.1f}% over {o['trajectories']} trajectories{reused} in "
               f"{out['wall_s']:.0f} s; wrote {json_path} and {Path(json_path).with_suffix('.md')}")
