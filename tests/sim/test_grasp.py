import pytest

pytest.importorskip("pybullet")


@pytest.mark.slow
def test_oracle_grasps_succeed(scene):
    from lyrn_runtime.sim.oracle import grasp_trial

    results = [grasp_trial(scene, seed) for seed in range(100, 110)]
    assert sum(r.success for r in results) >= 9, [r.to_dict() for r in results]
    assert all(r.protective_stops == 0 for r in results)


def test_one_oracle_grasp(scene):
    from lyrn_runtime.sim.oracle import grasp_trial

    r = grasp_trial(scene, 1)
    assert r.reached and r.success and r.min_mug_height >= 0.05
