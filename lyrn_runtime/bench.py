"""``lyrn bench``: latency of every runtime stage and of our affinity propagation against scikit-learn's.

Stages (per ``Policy.step``): ``preprocess`` (crop + resize + RGB of a full camera frame), ``inference``
(onnxruntime), ``postprocess`` (IoC threshold + affinity propagation + min-V selection), ``control``
(momentum, gain, clamps), ``recovery`` (the blocked-motion test, and the lift when it fires) and
``end_to_end`` (the whole step); ``undistort`` is the lens remap a real camera's frame gets before the
step (``lyrn_runtime.undistort``, not part of ``end_to_end``). A random-weight network rarely keeps
cells, so ``postprocess`` and ``control`` are also timed on synthetic output grids with a given number
of kept cells in 3 clusters (``postprocess@N``). Times in ms (p50, p99). JSON keys mirror the table;
with several ``--model`` the JSON is ``{"runs": [one such object per model, in order]}``.

``tail``: each stage's share of the slowest 1 % of steps, how many steps the scheduler preempted (an
involuntary context switch) and the percentiles of those it never did, and Python's garbage collections.
``floor`` (``lyrn_runtime.floor``, needs the onnx package): the network's FLOPs and parameters, its
GEMM twin and a large GEMM timed interleaved with inference (a fifth of ``--frames`` runs each), the
efficiency and onnxruntime's per-operator profile. ``compare`` (``--compare``,
``lyrn_runtime.bench_compare``): onnxruntime settings against the policy's defaults in one interleaved run.

Only ONNX files are timed here (no torch): ``lyrn bench-preset``, in the training half, exports a
random-weight network of a preset and times it through ``run_bench``.
"""

from __future__ import annotations

import gc
import os
import resource
import time
import warnings
from collections.abc import Callable, Sequence

import click
import numpy as np

from lyrn_runtime import cluster
from lyrn_runtime.bench_report import format_table, format_tail, report  # noqa: F401  (re-exported)
from lyrn_runtime.cluster import affinity_propagation, affinity_propagation_result
from lyrn_runtime.pose_model import KIND_KEY, POSE_KIND


def _pct(ts: list[float]) -> dict:
    a = 1e3 * np.asarray(ts)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


def synthetic_grid(S: int, n_cells: int, n_clusters: int = 3, seed: int = 0):
    """Grids ioc (S,S), V (S,S), u (S,S,6) with ``n_cells`` cells above 0.6 in ``n_clusters`` groups."""
    rng = np.random.default_rng(seed)
    ioc = np.full((S, S), 0.05, np.float32)
    V = rng.uniform(0.5, 1.0, (S, S)).astype(np.float32)
    u = rng.normal(0, 1, (S, S, 6)).astype(np.float32)
    idx = rng.choice(S * S, size=min(n_cells, S * S), replace=False)
    centres = rng.normal(0, 1, (n_clusters, 7))
    centres[:, 0] = np.abs(centres[:, 0]) * 0.3
    for j, k in enumerate(idx):
        r, c = divmod(int(k), S)
        x = centres[j % n_clusters] + rng.normal(0, 0.02, 7)
        ioc[r, c], V[r, c], u[r, c] = 0.9, x[0], x[1:]
    return ioc, V, u


def cluster_inputs(n: int, seed: int = 0) -> np.ndarray:
    """(n, 7) points in 3 well-separated groups (the typical kept cells of 3 mugs)."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 1, (3, 7))
    return centres[np.arange(n) % 3] + rng.normal(0, 0.05, (n, 7))


def _time(fn, reps: int) -> list[float]:
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return ts


def bench_clustering(sizes=(5, 20, 50), reps: int = 100) -> dict:
    try:
        from sklearn.cluster import AffinityPropagation
    except ImportError:
        AffinityPropagation = None
    out = {}
    for n in sizes:
        X = cluster_inputs(n)
        ours = _pct(_time(lambda X=X: affinity_propagation(X), reps))
        row = {"ours_ms": ours, "backend": cluster.BACKEND}
        if cluster.BACKEND != "numpy":  # the fallback loop, for reference
            row["ours_numpy_ms"] = _pct(
                _time(lambda X=X: affinity_propagation_result(X, backend="numpy"), reps))
        if AffinityPropagation is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sk = _pct(_time(lambda X=X: AffinityPropagation(random_state=0).fit(X), max(reps // 4, 5)))
                ap = AffinityPropagation(random_state=0).fit(X)
            row.update(
                sklearn_ms=sk,
                speedup_p50=sk["p50"] / ours["p50"],
                same_labels=bool(np.array_equal(affinity_propagation(X)[0], ap.labels_)),
                sklearn_n_iter=int(ap.n_iter_),
            )
        out[str(n)] = row
    return out


def sim_frames(scale: float, n: int = 8, seed: int = 0):
    """``(frames, qs)``: ``n`` camera frames of simulated scenes (1-4 mugs, the arm at a random start) and
    their joint angles, or None without pybullet. Rendered once, before timing."""
    try:
        from lyrn_runtime.sim.oracle import random_start
        from lyrn_runtime.sim.scene import SimScene
    except ImportError:
        return None
    frames, qs = [], []
    with SimScene() as scene:
        for i in range(n):
            scene.reset(seed * 1000 + i, n_mugs=1 + i % 4)
            qs.append(random_start(scene, np.random.default_rng([seed, i]), 0.3))
            frames.append(scene.render(scale))
    return frames, np.array(qs)


def bench_frames(meta, frame_scale: float, seed: int = 0) -> tuple[list, np.ndarray, str]:
    """``(images, qs, source)`` at ``frame_scale`` of the model's full frame: simulator scenes with mugs
    in view (so the kept cells and the clustering are realistic), or random noise without pybullet."""
    W, H = int(round(meta.full_size[0] * frame_scale)), int(round(meta.full_size[1] * frame_scale))
    sim = sim_frames(W / meta.full_size[0], n=8, seed=seed)
    if sim is not None:
        return sim[0], sim[1], "simulator scenes (1-4 mugs)"
    rng = np.random.default_rng(seed)
    imgs = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(4)]
    return imgs, rng.uniform(-np.pi, np.pi, (8, 6)), "random noise (pybullet not installed)"


STAGES = ("preprocess", "inference", "postprocess", "control", "recovery")

#: x86 flags of the int8 dot-product paths onnxruntime's kernels use, best first
INT8_DOT_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni")


def cpu_int8(cpuinfo: str | None = None) -> dict:
    """The CPU's model name and int8 dot-product path from ``/proc/cpuinfo`` (or its text): ``int8_dot``
    is the best of ``INT8_DOT_FLAGS``, ``"avx2"`` (u8 x s8 pairs summed in saturating int16: quantise
    with 7-bit weights, ``lyrn quantize --reduce-range``) or None where it cannot be read."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            return {"model": None, "int8_dot": None}
    model, flags = None, set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and model is None:
            model = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = set(value.split())
    best = next((f for f in INT8_DOT_FLAGS if f in flags), "avx2" if "avx2" in flags else None)
    return {"model": model, "int8_dot": best}


def time_steps(policy, imgs: list, qs: np.ndarray, frames: int) -> tuple[dict, list[int], list[int]]:
    """Per-stage times (s) of ``frames`` policy steps after a 20-step warm-up, the kept cells, and the
    involuntary context switches of this process's threads during each step (the scheduler preempting
    them for another process)."""
    for i in range(20):
        policy.step(imgs[i % len(imgs)], qs[i % len(qs)])
    stages: dict[str, list[float]] = {k: [] for k in (*STAGES, "end_to_end")}
    kept: list[int] = []
    switches: list[int] = []
    for i in range(frames):
        c0 = resource.getrusage(resource.RUSAGE_SELF).ru_nivcsw
        t = time.perf_counter()
        cmd = policy.step(imgs[i % len(imgs)], qs[i % len(qs)])
        stages["end_to_end"].append(time.perf_counter() - t)
        switches.append(resource.getrusage(resource.RUSAGE_SELF).ru_nivcsw - c0)
        kept.append(cmd.n_cells)
        for k in STAGES:
            stages[k].append(cmd.timings.get(k, 0.0))
    return stages, kept, switches


def tail_summary(stages: dict, switches: list[int], gc_collections: list[int]) -> dict:
    """Where the slowest 1 % of steps lose their time: each stage's mean excess (ms) over its median in
    those steps, the share of all steps and of those steps that were preempted (an involuntary context
    switch), the end-to-end percentiles of the steps that never were (None under 50 such steps), and the
    Python garbage collections per generation during the steps."""
    e2e = np.asarray(stages["end_to_end"])
    slow = e2e >= np.percentile(e2e, 99)
    sw = np.asarray(switches) > 0
    excess = {k: 1e3 * float(np.mean(np.asarray(v)[slow]) - np.median(v)) for k, v in stages.items()}
    return {
        "slowest_1pct_excess_ms": excess,
        "preempted_steps": float(sw.mean()),
        "preempted_slowest_1pct": float(sw[slow].mean()),
        "end_to_end_unpreempted": _pct(list(e2e[~sw])) if np.count_nonzero(~sw) >= 50 else None,
        "gc_collections": list(gc_collections),
    }


def time_undistort(imgs: list, reps: int, dist: tuple = (-0.12, 0.08, 5e-4, -3e-4, 0.0)) -> list[float]:
    """Times (s) of ``reps`` remaps of ``imgs`` through the undistorter of the shipped camera's ``K`` at
    the frames' size with ``dist`` (a typical webcam lens; the remap's cost depends on the size only)."""
    from lyrn_runtime.calibration_file import load
    from lyrn_runtime.undistort import Undistorter, scale_K

    cal, size = load(), (imgs[0].shape[1], imgs[0].shape[0])
    undistort = Undistorter(scale_K(cal.K, cal.image_size, size), dist, size)
    for img in imgs:  # warm-up
        undistort(img)
    ts = []
    for i in range(reps):
        img = imgs[i % len(imgs)]
        t = time.perf_counter()
        undistort(img)
        ts.append(time.perf_counter() - t)
    return ts


def time_synthetic(policy, cells: tuple, reps: int, seed: int = 0) -> dict:
    """``postprocess@Ncells`` and ``control@Ncells`` (ms) on synthetic grids with N kept cells."""
    out = {}
    for n in cells:
        ioc, V, u = synthetic_grid(policy.meta.grid, n, seed=seed)
        post, ctrl = [], []
        policy.reset()
        for _ in range(reps):
            cmd = policy.postprocess(ioc, V, u)
            post.append(cmd.timings["postprocess"])
            ctrl.append(cmd.timings["control"])
        out[f"postprocess@{n}cells"] = _pct(post)
        out[f"control@{n}cells"] = _pct(ctrl)
    return out


def run_bench(
    model: str | os.PathLike,
    frames: int = 1000,
    threads: int = 2,
    frame_scale: float = 1.0,
    cells: tuple = (10, 40),
    seed: int = 0,
    label: str | None = None,
    clustering: dict | None = None,
    floor: bool = True,
    compare: Sequence[str] = (),
    compare_period: float | None = None,
) -> dict:
    """Time the ONNX ``model``, named ``label`` in the result (default: its path). ``clustering``: a
    ``bench_clustering`` result to attach (computed when None, so several models can share one).
    ``floor``: add the floor; ``compare``: settings to compare (``bench_compare``), one step every
    ``compare_period`` s (default ``InterleaveConfig.period``)."""
    from lyrn_runtime.calibration_file import load as load_calibration
    from lyrn_runtime.pose_model import load_policy, model_kind

    # LyRN, or PBVS with the shipped simulated camera's calibration (PnP needs one)
    calib = load_calibration() if model_kind(model) == POSE_KIND else None
    policy = load_policy(model, calib=calib, threads=threads)
    m = policy.meta
    imgs, qs, source = bench_frames(m, frame_scale, seed)
    gc0 = [g["collections"] for g in gc.get_stats()]
    stages, kept, switches = time_steps(policy, imgs, qs, frames)
    collections = [g["collections"] - c for g, c in zip(gc.get_stats(), gc0, strict=True)]
    tail = tail_summary(stages, switches, collections)
    stages["undistort"] = time_undistort(imgs, frames)
    W, H = int(round(m.full_size[0] * frame_scale)), int(round(m.full_size[1] * frame_scale))
    return {
        "model": str(model) if label is None else label,
        "quantization": m.extra.get("lyrn.quantization"),
        "cpu": cpu_int8(),
        "threads": threads,
        "frames": frames,
        "frame_size": [W, H],
        "frames_source": source,
        "kept_cells_mean": float(np.mean(kept)),
        "input_size": m.input_size,
        "grid": m.grid,
        "stages_ms": {
            **{k: _pct(v) for k, v in stages.items()},
            # the LyRN post-processing on synthetic grids; a pose model has no cells to cluster
            **(time_synthetic(policy, cells, max(frames // 2, 50), seed) if m.extra.get(KIND_KEY) != POSE_KIND
               else {}),
        },
        "tail": tail,
        "clustering": bench_clustering() if clustering is None else clustering,
        **({"floor": bench_floor(policy, model, imgs, qs, threads, frames)} if floor else {}),
        **({"compare": bench_compare(model, compare, imgs, qs, threads, frames, compare_period)}
           if compare else {}),
    }


def bench_floor(policy, model, imgs: list, qs: np.ndarray, threads: int, frames: int) -> dict:
    """``floor.run_floor`` on the first frame, ``frames // 5`` runs; without onnx, the reason."""
    from pathlib import Path

    from lyrn_runtime.floor import FloorConfig, run_floor
    from lyrn_runtime.preprocess import preprocess

    try:
        import onnx  # noqa: F401
    except ImportError:
        return {"skipped": "the floor needs the onnx package: pip install onnx (or 'lyrn[train]')"}
    rgb = preprocess(imgs[0], policy.crop_resize)
    cfg = FloorConfig(runs=max(frames // 5, 2))
    return run_floor(policy, Path(model).read_bytes(), rgb, qs[0], threads, cfg)


def bench_compare(model, specs, imgs: list, qs: np.ndarray, threads: int, frames: int,
                  period: float | None) -> dict:
    """``bench_compare.run_compare`` of ``specs`` with ``frames`` steps per setting."""
    from dataclasses import replace

    from lyrn_runtime.bench_compare import run_compare
    from lyrn_runtime.interleave import InterleaveConfig

    cfg = InterleaveConfig() if period is None else replace(InterleaveConfig(), period=period)
    return run_compare(model, specs, imgs, qs, threads, frames, cfg)


def bench_options(f: Callable) -> Callable:
    """The timing options shared by ``lyrn bench`` and ``lyrn bench-preset``."""
    options = [
        click.option(
            "--frames",
            default=1000,
            show_default=True,
            type=click.IntRange(10, 10**6),
            help="Policy steps to time (>= 1000 for the reported numbers).",
        ),
        click.option(
            "--threads",
            default=2,
            show_default=True,
            type=click.IntRange(1, 64),
            help="onnxruntime intra-op threads.",
        ),
        click.option(
            "--frame-scale",
            default=1.0,
            show_default=True,
            type=click.FloatRange(0.1, 2.0),
            help="Camera frame size as a fraction of the model's full_size (1.0 = the real 1280x768 camera).",
        ),
        click.option(
            "--json", "json_path", type=click.Path(dir_okay=False), help="Write the results here (JSON, ms)."
        ),
    ]
    for option in reversed(options):
        f = option(f)
    return f


@click.command("bench")
@click.option(
    "--model",
    "models",
    multiple=True,
    type=click.Path(exists=True, dir_okay=False),
    help="ONNX model to time; repeat to time several. A random-weight network of a preset: "
    "'lyrn bench-preset' (needs torch).",
)
@click.option("--no-floor", is_flag=True, help="Skip the floor (FLOPs, GEMM twin, efficiency, profile).")
@click.option(
    "--compare",
    "compare",
    multiple=True,
    metavar="SETTING",
    help="onnxruntime setting to time against the defaults in one interleaved run (--frames steps each): "
    "field=value[,field=value] over policy.OrtOptions and threads, e.g. spinning=false, feed=binding, "
    "threads=1; model=PATH times another ONNX file (an int8 variant, another network); 'standard' = "
    "every single-field change. Repeatable.",
)
@click.option(
    "--compare-period",
    type=click.FloatRange(0.0, 1000.0),
    help="ms from one step's start to the next in --compare (0 = back to back; the camera's period is "
    "ControlConfig.dt).",
)
@bench_options
def bench_cmd(models, no_floor, compare, compare_period, frames, threads, frame_scale, json_path):
    """Time every runtime stage (p50/p99 ms), compare our affinity propagation with scikit-learn's, and
    state the floor (network FLOPs against this CPU's GEMM speed)."""
    if not models:
        raise click.UsageError(
            "pass --model PATH (an ONNX file; repeatable); for a random-weight network of a preset "
            "use 'lyrn bench-preset --preset edge' (needs torch)"
        )
    from lyrn_runtime.bench_compare import expand, resolve_setting

    for spec in expand(compare, threads):
        try:
            resolve_setting(spec, threads, None)
        except ValueError as e:
            raise click.BadParameter(str(e), param_hint="--compare") from None
    results: list[dict] = []
    for m in models:  # the clustering rows are timed once, after the first model loads
        clustering = results[0]["clustering"] if results else None
        period = None if compare_period is None else compare_period * 1e-3
        results.append(run_bench(m, frames, threads, frame_scale, clustering=clustering, floor=not no_floor,
                                 compare=compare, compare_period=period))
    report(results, json_path)
