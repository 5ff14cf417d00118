import pytest

from lyrn_runtime import bench, cluster


def test_bench_clustering_rows_and_table():
    pytest.importorskip("sklearn")
    rows = bench.bench_clustering(sizes=(5, 20), reps=3)
    assert set(rows) == {"5", "20"}
    for r in rows.values():
        assert r["backend"] == cluster.BACKEND and r["same_labels"]
        assert r["ours_ms"]["n"] == 3 and r["ours_ms"]["p50"] > 0 and r["speedup_p50"] > 0
        assert ("ours_numpy_ms" in r) == (cluster.BACKEND == "c")
    res = dict(model="m", threads=1, frames=10, frame_size=[2, 2], input_size=128, grid=16,
               frames_source="synthetic", kept_cells_mean=3.0,
               stages_ms={"postprocess": {"p50": 0.1, "p99": 0.2, "n": 10}}, clustering=rows)
    table = bench.format_table(res)
    assert f"(ours: the {cluster.BACKEND} loop)" in table and "N = 20" in table


def test_synthetic_grid_keeps_the_requested_cells():
    ioc, V, u = bench.synthetic_grid(16, 40)
    assert int((ioc > 0.6).sum()) == 40 and V.shape == (16, 16) and u.shape == (16, 16, 6)
