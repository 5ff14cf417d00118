"""benchmarks/side_by_side.py: the README's LyRN / PBVS / oracle table comes from the result files."""

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]




def test_every_cell_comes_from_its_result_file(tmp_path, benchmark_script):
    mod = benchmark_script("side_by_side")
    results = ROOT / "exports" / "results"
    text = mod.table(results, ROOT)
    rows = {line.split(" | ")[0].strip("| *"): line for line in text.splitlines()[2:]}
    for folder, files in mod.COLUMNS.values():
        d = json.loads((results / folder / files["table3"]).read_text())
        assert f"{d['summary']['overall']['GSS_percent']:.1f} %" in rows["Table III, all 400"]
    pose = json.loads((results / "pbvs-pose" / "pose.json").read_text())
    assert f"{pose['add_s']['accuracy_percent']:.1f} %" in rows["ADD-S < 12 mm, 1000 held-out images"]
    # a missing file prints "-", not an error
    empty = mod.table(tmp_path, ROOT)
    assert "| **-** | **-** | **-** |" in empty
