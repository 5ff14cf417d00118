"""The ``lyrn bench`` report: the stage table, the tail lines and the JSON (``report``)."""

from __future__ import annotations

import json
from collections.abc import Sequence

import click


def format_table(res: dict) -> str:
    cpu = res.get("cpu") or {}
    lines = [
        f"model: {res['model']}  threads {res['threads']}  frames {res['frames']}  frame {res['frame_size']}"
        f"  input {res['input_size']} grid {res['grid']}",
        f"weights: {res.get('quantization') or 'float32'}; CPU {cpu.get('model') or '?'}, int8 dot product: "
        f"{cpu.get('int8_dot') or '?'}",
        f"frames from {res['frames_source']}, {res['kept_cells_mean']:.1f} kept cells per frame on average",
        f"{'stage':24s} {'p50 ms':>9s} {'p99 ms':>9s}",
    ]
    for k, v in res["stages_ms"].items():
        lines.append(f"{k:24s} {v['p50']:9.3f} {v['p99']:9.3f}")
    if "tail" in res:
        lines.append(format_tail(res["tail"]))
    backend = next(iter(res["clustering"].values()), {}).get("backend", "?")
    lines.append(f"{'affinity propagation':24s} {'ours p50':>9s} {'sk p50':>9s} {'speedup':>8s} {'same':>5s}"
                 f" {'numpy loop':>10s}   (ours: the {backend} loop)")
    for n, r in res["clustering"].items():
        if "sklearn_ms" in r:
            numpy_loop = f"{r['ours_numpy_ms']['p50']:10.3f}" if "ours_numpy_ms" in r else f"{'-':>10s}"
            lines.append(
                f"{'N = ' + n:24s} {r['ours_ms']['p50']:9.3f} {r['sklearn_ms']['p50']:9.3f} "
                f"{r['speedup_p50']:7.1f}x {str(r['same_labels']):>5s} {numpy_loop}"
            )
        else:
            lines.append(f"{'N = ' + n:24s} {r['ours_ms']['p50']:9.3f} {'(no sklearn)':>9s}")
    if "floor" in res:
        from lyrn_runtime.floor import format_floor

        lines.append(res["floor"]["skipped"] if "skipped" in res["floor"] else format_floor(res["floor"]))
    if "compare" in res:
        from lyrn_runtime.bench_compare import format_compare

        lines.append(format_compare(res["compare"]))
    return "\n".join(lines)


def format_tail(t: dict) -> str:
    """Two lines: the slowest 1 % of steps' excess per stage; preemption and garbage collections."""
    ex = t["slowest_1pct_excess_ms"]
    parts = ", ".join(f"{k} {v:+.2f}" for k, v in ex.items() if k != "end_to_end" and abs(v) >= 0.005)
    clean = t["end_to_end_unpreempted"]
    clean = (f"; steps never preempted: p50 {clean['p50']:.3f}, p99 {clean['p99']:.3f} ms (n {clean['n']})"
             if clean else "")
    return (f"tail: the slowest 1% of steps take {ex['end_to_end']:+.2f} ms over the median ({parts})\n"
            f"preempted (an involuntary context switch): {100 * t['preempted_steps']:.0f}% of steps, "
            f"{100 * t['preempted_slowest_1pct']:.0f}% of the slowest 1%{clean}; "
            f"Python garbage collections per generation {t['gc_collections']}")


def format_models(results: Sequence[dict]) -> str:
    """Every model's inference and end-to-end p50 / p99 as a ratio to the first model's (an int8 variant
    against its float32 source when given as ``--model FP32 --model INT8``). The models run one after the
    other, so a change of machine load between them enters the ratio."""
    base = results[0]["stages_ms"]
    lines = [f"{'against ' + str(results[0]['model']):44s} {'inference p50':>14s} {'p99':>6s} "
             f"{'end to end p50':>15s} {'p99':>6s}"]
    for r in results[1:]:
        s = r["stages_ms"]
        ratios = [s[k][p] / base[k][p] for k in ("inference", "end_to_end") for p in ("p50", "p99")]
        lines.append(f"{str(r['model']) + ' (' + (r.get('quantization') or 'float32')[:20] + ')':44s} "
                     f"{ratios[0]:13.2f}x {ratios[1]:5.2f}x {ratios[2]:14.2f}x {ratios[3]:5.2f}x")
    return "\n".join(lines)


def report(results: Sequence[dict], json_path: str | None) -> None:
    """Print one table per result; write the JSON (one object, or ``{"runs": [...]}`` for several)."""
    from lyrn_runtime.atomic import atomic_write_text

    click.echo("\n\n".join(format_table(r) for r in results))
    if len(results) > 1:
        click.echo("\n" + format_models(results))
    if json_path:
        out = results[0] if len(results) == 1 else {"runs": list(results)}
        atomic_write_text(json_path, json.dumps(out, indent=2) + "\n")
