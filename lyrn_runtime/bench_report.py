"""The ``lyrn bench`` report: the stage table, the tail lines and the JSON (``report``)."""

from __future__ import annotations

import json
from collections.abc import Sequence

import click


def format_table(res: dict) -> str:
    lines = [
        f"model: {res['model']}  threads {res['threads']}  frames {res['frames']}  frame {res['frame_size']}"
        f"  input {res['input_size']} grid {res['grid']}",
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


def report(results: Sequence[dict], json_path: str | None) -> None:
    """Print one table per result; write the JSON (one object, or ``{"runs": [...]}`` for several)."""
    from lyrn_runtime.atomic import atomic_write_text

    click.echo("\n\n".join(format_table(r) for r in results))
    if json_path:
        out = results[0] if len(results) == 1 else {"runs": list(results)}
        atomic_write_text(json_path, json.dumps(out, indent=2) + "\n")
