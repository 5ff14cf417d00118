"""Closed loops in the simulator: the --oracle grasps a mug; a tiny random model runs end to end."""

import importlib.util

import pytest

pytest.importorskip("pybullet")
if (
    importlib.util.find_spec("lyrn_runtime.sim.scene") is None
    or importlib.util.find_spec("lyrn_runtime.sim.rtde") is None
):
    pytest.skip("the simulator (lyrn_runtime.sim.scene / rtde) is not there yet", allow_module_level=True)


@pytest.fixture(scope="module")
def scene():
    from lyrn_runtime.sim.scene import SimScene

    s = SimScene()
    yield s
    s.close()


def test_oracle_grasps_a_mug(scene, tmp_path):
    from lyrn_runtime.run import run_sim, summary_line

    d = run_sim(oracle=True, seed=1, mugs=2, max_time=8.0, scene=scene)
    assert d["status"] == "converged", summary_line(d)
    assert d["grasped"] and d["success"], d["judge"]
    assert d["object_detected"]  # the fingers stopped on the mug's inner wall, short of their stroke
    assert d["judge"]["pos_error_m"] < 0.02 and d["judge"]["mug_height_m"] > 0.05
    assert d["frames"] > 10 and d["periods"] > 9 * d["frames"]


def test_tiny_model_closed_loop_end_to_end(scene, tmp_path):
    pytest.importorskip("torch")
    if importlib.util.find_spec("lyrn_train.network") is None:
        pytest.skip("lyrn_train.network is not there yet")
    from lyrn_runtime.run import run_sim
    from lyrn_train.export import random_model_onnx

    path = tmp_path / "tiny.onnx"
    random_model_onnx("tiny", path)
    d = run_sim(model=str(path), seed=2, mugs=1, max_time=0.5, scene=scene, video=str(tmp_path / "v.mp4"))
    assert d["frames"] >= 20 and d["status"] in ("timeout", "converged", "stopped")
    assert d["status"] != "error", d["reason"]
    assert sum(d["status_counts"].values()) == d["frames"]
    assert (tmp_path / "v.mp4").stat().st_size > 1000
