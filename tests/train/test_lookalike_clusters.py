"""benchmarks/lookalike_clusters.py: the clusters of a look-alike reach, under a control override."""

import json
from pathlib import Path

from click.testing import CliRunner

MODEL = Path(__file__).resolve().parents[2] / "exports" / "lyrn-edge.onnx"


def test_rows_follow_the_policy_and_record_the_override(benchmark_script, tmp_path):
    mod = benchmark_script("lookalike_clusters")
    out = tmp_path / "la.json"
    args = [str(MODEL), "--trajectories", "1", "--seconds", "0.2", "--every", "5", "--json", str(out)]
    res = CliRunner().invoke(mod.main, [*args, "--control", "ioc_power=2"])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["control_overrides"] == {"ioc_power": 2.0}
    rows = doc["rows"]
    assert rows and {r["t"] for r in rows} <= {0.0, 0.1, 0.2}
    for t in {r["t"] for r in rows}:  # one followed cluster per sampled frame, IoC above the threshold
        frame = [r for r in rows if r["t"] == t]
        assert sum(r["followed"] for r in frame) == 1
        assert all(0.6 < r["ioc_mean"] <= r["ioc_max"] <= 1.0 for r in frame)
    bad = CliRunner().invoke(mod.main, [*args, "--control", "ioc_power=-1"])
    assert bad.exit_code != 0 and "ioc_power" in bad.output
