"""Print the LyRN / PBVS / oracle side-by-side table of the README and the pose model's card from the
committed result files (``exports/results/<model>/``), so that every cell names a measured file.

    .venv/bin/python benchmarks/side_by_side.py [--results exports/results]

Rows: Table III grasp success per mug count and overall (``table3-v2*.json``), the dynamic protocol, each
shift of the suite (first 40), ADD-S and Table II (PBVS only), ``lyrn bench`` end-to-end latency and the
model file's size. A cell without a result file prints "-".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: column -> (results folder, file of each row kind); the LyRN column is the shipped model's default settings.
#: ``bench_model``: the model's path as the bench JSON names it (one bench run for both learnt columns)
COLUMNS = {
    "LyRN edge (`lyrn-edge.onnx`)": (
        "edge-tower5",
        {
            "table3": "table3.json",
            "dynamic": "dynamic.json",
            "bench": "bench.json",
            "bench_model": "runs/tower5/model.onnx",
            "model": "exports/lyrn-edge.onnx",
        },
    ),
    "PBVS (`pbvs-pose.onnx`)": (
        "pbvs-pose",
        {
            "table3": "table3-v2.json",
            "dynamic": "dynamic-v2.json",
            "bench": "../edge-tower5/bench.json",
            "bench_model": "exports/pbvs-pose.onnx",
            "pose": "pose.json",
            "model": "exports/pbvs-pose.onnx",
        },
    ),
    "oracle (exact cLf)": ("oracle", {"table3": "table3-v2.json", "dynamic": "dynamic-v2.json"}),
}
SHIFTS = ("empty", "lookalikes", "camera-error", "colour", "occlusion", "far", "light", "packed")


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _first(d: dict | None, n: int) -> dict | None:
    """An evaluation's first ``n`` trajectories (indices below ``n``) as an evaluation with its summary."""
    if d is None:
        return None
    from lyrn_train.report import aggregate

    trs = [t for t in d["trajectories"] if t["index"] < n]
    return {**d, "trajectories": trs, "summary": aggregate(trs)} if len(trs) == n else None


def _shift40(folder: Path, shift: str) -> dict | None:
    """The first 40 trajectories of a shift: its 40 file, else the first 40 of its suite file (80)."""
    d = _load(folder / f"table3-{shift}-40.json")
    return d if d is not None else _first(_load(folder / f"table3-{shift}-80.json"), 40)


def _gss(d: dict | None, key: str | None = None) -> str:
    if d is None:
        return "-"
    s = d["summary"]["overall"] if key is None else d["summary"]["per_mug_count"].get(key)
    return "-" if s is None else f"{s['GSS_percent']:.1f} %"


def _bench(d: dict | None, label: str) -> str:
    """End-to-end p50 / p99 of the run whose model is ``label`` (the path as the bench JSON gives it)."""
    if d is None:
        return "-"
    rows = d.get("runs", [d])  # lyrn bench --json: one run, or {"runs": [...]} for several models
    for r in rows:
        if Path(r["model"]) == Path(label):
            e = r["stages_ms"]["end_to_end"]
            return f"{e['p50']:.2f} / {e['p99']:.2f} ms"
    return "-"


def table(results: Path, root: Path) -> str:
    cols = list(COLUMNS)
    out = ["| | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]

    def row(name, cells):
        out.append(f"| {name} | " + " | ".join(cells) + " |")

    files = {c: (results / folder, f) for c, (folder, f) in COLUMNS.items()}
    t3 = {c: _load(d / f["table3"]) if "table3" in f else None for c, (d, f) in files.items()}
    for n in ("1", "2", "3", "4"):
        row(f"Table III, {n} mug{'s' if n != '1' else ''} (100 each)", [_gss(t3[c], n) for c in cols])
    row("**Table III, all 400**", [f"**{_gss(t3[c])}**" for c in cols])
    row(
        "dynamic (40, mug moved)",
        [_gss(_load(d / f["dynamic"])) if "dynamic" in f else "-" for d, f in files.values()],
    )
    for s in SHIFTS:
        what = "success: no motion" if s == "empty" else "grasp success"
        row(
            f"shift `{s}`, first 40 ({what})",
            [_gss(_shift40(d, s)) for d, _f in files.values()],
        )
    pose = {c: _load(d / f["pose"]) if "pose" in f else None for c, (d, f) in files.items()}
    row(
        "ADD-S < 12 mm, 1000 held-out images",
        [f"{p['add_s']['accuracy_percent']:.1f} %" if p and "add_s" in p else "-" for p in pose.values()],
    )
    row(
        "Table II: followed pose within 3 cm, 1 / 2 / 3 / 4 mugs",
        [
            " / ".join(f"{p['table2'][n]['followed_percent']:.1f}" for n in "1234") + " %"
            if p and "table2" in p
            else "-"
            for p in pose.values()
        ],
    )
    row(
        "`lyrn bench` end to end p50 / p99 (2 threads)",
        [_bench(_load(d / f["bench"]), f["bench_model"]) if "bench" in f else "-" for d, f in files.values()],
    )
    row(
        "model file",
        [
            f"{(root / f['model']).stat().st_size / 1e6:.1f} MB"
            if "model" in f and (root / f["model"]).is_file()
            else "-"
            for _d, f in files.values()
        ],
    )
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    root = Path(__file__).resolve().parents[1]
    ap.add_argument("--results", type=Path, default=root / "exports" / "results")
    print(table(ap.parse_args().results, root))


if __name__ == "__main__":
    main()
