"""The executor (lyrn_train.executor): the local pool keeps its order and seeds, and a local Ray instance
gives the same shard files and the same per-trajectory results as the pool."""

import hashlib
from dataclasses import replace

import pytest

from lyrn_train.executor import ExecutorConfig, PoolExecutor, make_executor, run_unordered

_SEEN: list = []


def _init(tag):
    _SEEN.append(tag)


def _square(x):
    return x * x


def test_config_is_validated_and_recorded():
    assert ExecutorConfig().record() == {"executor": "pool", "workers": 1, "address": None}
    with pytest.raises(ValueError, match="kind"):
        ExecutorConfig(kind="dask")
    with pytest.raises(ValueError, match="workers"):
        ExecutorConfig(workers=0)
    with pytest.raises(ValueError, match="address"):
        ExecutorConfig(address="auto")
    assert isinstance(make_executor(workers=3), PoolExecutor) and make_executor(workers=3).workers == 3


def test_pool_of_one_runs_here_in_order_and_two_give_the_same_results():
    _SEEN.clear()
    with run_unordered(make_executor(workers=1), _init, ("here",), _square, range(5)) as it:
        assert list(it) == [0, 1, 4, 9, 16]
    assert _SEEN == ["here"]
    with run_unordered(make_executor(workers=2), _init, ("child",), _square, range(7)) as it:
        assert sorted(it) == [x * x for x in range(7)]
    assert _SEEN == ["here"]  # the workers' state is theirs


def test_ray_is_named_as_an_extra_when_missing(monkeypatch):
    import builtins

    from lyrn_runtime.cli import install_hint
    from lyrn_train.executor import import_ray

    real = builtins.__import__

    def no_ray(name, *a, **k):
        if name == "ray":
            raise ImportError("No module named 'ray'", name="ray")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ImportError) as e:
        import_ray()
    assert "lyrn[cluster]" in install_hint(e.value)


# ----------------------------------------------------------------------------- Ray against the pool
@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    pytest.importorskip("pybullet")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield make_executor(ExecutorConfig(kind="ray", workers=2))
    ray.shutdown()


def _shard_digests(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("shard-*.npz"))}


def test_ray_datagen_writes_the_pools_shards_byte_for_byte(ray_local, tmp_path):
    from lyrn_train.datagen import DatagenConfig, generate

    cfg = DatagenConfig(preset="tiny", scenes=6, samples_per_scene=2, scenes_per_shard=2, seed=5)
    pool = generate(cfg, tmp_path / "pool", progress=False, executor=make_executor(workers=2))
    ray = generate(cfg, tmp_path / "ray", progress=False, executor=ray_local)
    assert pool["shards"] == ray["shards"] and len(pool["shards"]) == 3
    assert ray["generation"]["executor"] == "ray"
    assert _shard_digests(tmp_path / "pool") == _shard_digests(tmp_path / "ray")


@pytest.fixture(scope="module")
def tiny_onnx(tmp_path_factory):
    from lyrn_train.export import random_model_onnx

    path = tmp_path_factory.mktemp("executor") / "tiny.onnx"
    random_model_onnx("tiny", path)
    return path


def test_ray_dagger_collects_the_pools_states(ray_local, tiny_onnx, tmp_path):
    from lyrn_train.dagger import DaggerConfig, collect, file_sha256

    cfg = DaggerConfig(model=str(tiny_onnx), preset="tiny", model_sha256=file_sha256(tiny_onnx), scenes=2,
                       starts_per_scene=1, max_time=0.3, record_every=5, scenes_per_shard=1, val_every=2)
    collect(cfg, tmp_path / "pool", progress=False, executor=make_executor(workers=2))
    collect(cfg, tmp_path / "ray", progress=False, executor=ray_local)
    assert _shard_digests(tmp_path / "pool") == _shard_digests(tmp_path / "ray") != {}


def _outcomes(out):
    assert out["complete"]
    return [{k: v for k, v in t.items() if k != "wall_s"} for t in out["trajectories"]]


def test_ray_closed_loop_gives_the_pools_per_trajectory_results(ray_local):
    from lyrn_train.closed_loop import PROTOCOLS, evaluate_closed_loop

    protocol = replace(PROTOCOLS["table3"], max_time=0.6)
    kw = dict(limit=2, progress=False)
    pool = evaluate_closed_loop(None, True, protocol, executor=make_executor(workers=2), **kw)
    ray = evaluate_closed_loop(None, True, protocol, executor=ray_local, **kw)
    assert (pool["executor"], ray["executor"]) == ("pool", "ray")
    assert _outcomes(pool) == _outcomes(ray) and [t["index"] for t in ray["trajectories"]] == [0, 1]


def test_ray_fault_campaign_gives_the_pools_per_trajectory_results(ray_local, tiny_onnx):
    from lyrn_train.faults import CampaignConfig, run_campaign

    cfg = CampaignConfig(trajectories=2, max_time=0.5)
    pool = run_campaign(str(tiny_onnx), cfg, progress=False, executor=make_executor(workers=2))
    ray = run_campaign(str(tiny_onnx), cfg, progress=False, executor=ray_local)
    assert _outcomes(pool) == _outcomes(ray)


def _read(path):
    _SEEN.append(open(path, "rb").read())


def test_ray_workers_get_the_input_files_they_lack(ray_local, tmp_path, monkeypatch):
    import ray

    from lyrn_train.executor import _RayWorker

    monkeypatch.chdir(tmp_path)  # a worker node's directory, without the driver's files
    _SEEN.clear()
    w = _RayWorker(_read, ("runs/m.onnx",), _square, {"runs/m.onnx": ray.put(b"model bytes")})
    assert _SEEN == [b"model bytes"] and w.run(3) == 9
    (tmp_path / "runs" / "m.onnx").write_bytes(b"stale")
    _RayWorker(_read, ("runs/m.onnx",), _square, {"runs/m.onnx": ray.put(b"model bytes")})
    assert _SEEN[-1] == b"model bytes"
