import pytest

pytest.importorskip("pybullet")


@pytest.fixture(scope="module")
def scene():
    from lyrn_runtime.sim.scene import SimScene

    s = SimScene()
    yield s
    s.close()
