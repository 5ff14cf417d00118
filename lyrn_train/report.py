"""The closed-loop results as tables: per mug count and overall GSS with its Wilson 95 % interval, MAE/MRE
of V and u along the trajectories, convergence times, switches, stops, recoveries and moves."""

from __future__ import annotations

import numpy as np

from lyrn_train.stats import wilson_interval


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def aggregate(results: list[dict]) -> dict:
    """Per mug count and overall: GSS (%), MAE/MRE of V and u (frame-weighted means over trajectories),
    median time to converge, target switches, protective stops, no_target frames."""

    def block(rs):
        if not rs:
            return None
        n_err = sum(r["error_frames"] for r in rs)

        def fw(key):  # frame-weighted mean of per-trajectory means
            tot = sum(r[key] * r["error_frames"] for r in rs if r[key] is not None)
            return tot / n_err if n_err else None

        conv = [r["time_s"] for r in rs if r["converged"]]
        ret = [r["retarget_frames"] for r in rs if r.get("moved")]
        return {
            "trajectories": len(rs),
            "successes": sum(r["success"] for r in rs),
            "GSS_percent": 100.0 * sum(r["success"] for r in rs) / len(rs),
            "GSS_ci95": wilson_interval(sum(r["success"] for r in rs), len(rs)),
            "V_mae": fw("V_mae"),
            "u_mae": fw("u_mae"),
            "V_mre": fw("V_mre"),
            "u_mre": fw("u_mre"),
            "converged": len(conv),
            "time_to_converge_median_s": float(np.median(conv)) if conv else None,
            "target_switches_mean": _mean([r["target_switches"] for r in rs]),
            "protective_stops": sum(r["protective_stops"] for r in rs),
            "no_target_frames_mean": _mean([r["no_target_frames"] for r in rs]),
            "recoveries": sum(r.get("recoveries", 0) for r in rs),
            "trajectories_with_recovery": sum(r.get("recoveries", 0) > 0 for r in rs),
            "moved": len(ret),
            "retargeted": sum(x is not None for x in ret),
            "retarget_frames_median": float(np.median([x for x in ret if x is not None]))
            if any(x is not None for x in ret)
            else None,
        }

    counts = sorted({r["n_mugs"] for r in results})
    return {
        "per_mug_count": {str(n): block([r for r in results if r["n_mugs"] == n]) for n in counts},
        "overall": block(results),
    }


def _f(v, fmt="{:.3f}"):
    return "-" if v is None else fmt.format(v)


def _ci(b: dict) -> str:
    lo, hi = b.get("GSS_ci95") or wilson_interval(b["successes"], b["trajectories"])
    return f"{lo:.1f}-{hi:.1f}"


def markdown_table(summary: dict, title: str) -> str:
    rows = [
        f"### {title}",
        "",
        "| # objs | MAE V | MAE u | MRE V | MRE u | GSS (%) | 95 % CI | trajectories "
        "| t converge (s, median) | target switches (mean) | protective stops | no_target frames (mean) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    blocks = list(summary["per_mug_count"].items()) + [("All", summary["overall"])]
    for name, b in blocks:
        rows.append(
            f"| {name} | {_f(b['V_mae'], '{:.4f}')} | {_f(b['u_mae'])} | {_f(b['V_mre'], '{:.2f}')} | "
            f"{_f(b['u_mre'], '{:.2f}')} | {b['GSS_percent']:.1f} | {_ci(b)} | {b['trajectories']} | "
            f"{_f(b['time_to_converge_median_s'], '{:.2f}')} | {_f(b['target_switches_mean'], '{:.2f}')} | "
            f"{b['protective_stops']} | {_f(b['no_target_frames_mean'], '{:.1f}')} |"
        )
    o = summary["overall"]
    if o.get("recoveries"):
        rows += ["", f"Blocked-motion recovery: {o['recoveries']} lifts in {o['trajectories_with_recovery']} "
                 f"trajectories."]
    if o.get("moved"):
        rows += [
            "",
            f"Dynamic: mug moved in {o['moved']} trajectories, re-targeted in {o['retargeted']}, "
            f"median {_f(o['retarget_frames_median'], '{:.0f}')} frames (50 Hz) to re-target.",
        ]
    return "\n".join(rows) + "\n"
