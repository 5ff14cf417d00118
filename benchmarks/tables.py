"""Print the Markdown tables of the model card and the ablation from the committed result JSON files.

    .venv/bin/python benchmarks/tables.py exports/results/edge-dagger4/table1.json ...

Each argument is a result file of ``lyrn evaluate offline`` (Table I), ``lyrn evaluate closed-loop``
(Table III), ``lyrn bench`` or ``lyrn export --json``; the kind is recognised from its keys.
"""

from __future__ import annotations

import json
import sys


def _f(v, fmt="{:.4f}"):
    return "-" if v is None else fmt.format(v)


def table1(name: str, d: dict) -> str:
    m = d.get("metrics", d)
    return (f"| {name} | {_f(m['V_mae'])} | {_f(m['u_mae'])} | {_f(m['V_mre'], '{:.3f}')} | "
            f"{_f(m['u_mre'], '{:.3f}')} | {_f(m['diff_error'])} | {_f(m['ioc_precision'], '{:.3f}')} | "
            f"{_f(m['ioc_recall'], '{:.3f}')} |")


def bench(d: dict) -> str:
    rows = ["| stage | p50 ms | p99 ms |", "|---|---|---|"]
    for k, v in d["stages_ms"].items():
        rows.append(f"| {k} | {v['p50']:.3f} | {v['p99']:.3f} |")
    rows += ["", "| affinity propagation | ours p50 ms | scikit-learn p50 ms | speedup | same labels |",
             "|---|---|---|---|---|"]
    for n, r in d.get("clustering", {}).items():
        sk = (r.get("sklearn_ms") or {}).get("p50")
        rows.append(f"| N = {n} | {r['ours_ms']['p50']:.3f} | {_f(sk, '{:.3f}')} | "
                    f"{_f(r.get('speedup_p50'), '{:.1f}x')} | {r.get('same_labels')} |")
    return "\n".join(rows)


def main(paths: list[str]) -> None:
    t1 = []
    for p in paths:
        d = json.load(open(p))
        if "summary" in d and "trajectories" in d:
            from lyrn_train.closed_loop import markdown_table

            print(markdown_table(d["summary"], f"{p} ({len(d['trajectories'])} trajectories)"))
        elif "stages_ms" in d:
            print(f"### {p}\n\n{bench(d)}\n")
        elif "V_mae" in d.get("metrics", d):
            t1.append(table1(p, d))
    if t1:
        print("| model | MAE V | MAE u | MRE V | MRE u | diff. error | IoC precision | IoC recall |")
        print("|---|---|---|---|---|---|---|---|")
        print("\n".join(t1))


if __name__ == "__main__":
    main(sys.argv[1:])
