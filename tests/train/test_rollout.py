"""The kinematic cLf rollout of datagen: the C kernel (lyrn_train/_rollout.c) against the numpy reference
(``lyrn_runtime.lyapunov.clf_control`` stepped in Python), per step and over whole rollouts, including
the damped (near-singular) and clamped branches, and the datasets both write."""

import os

import numpy as np
import pytest

from lyrn_runtime import kinematics as kin
from lyrn_runtime.lyapunov import DEFAULT_CLF, clf_control
from lyrn_runtime.se3 import exp_se3
from lyrn_train import scene_sampler as ss
from lyrn_train.datagen_config import RolloutConfig

needs_c = pytest.mark.skipif(ss.ROLLOUT_BACKEND != "c", reason="C rollout not built")


def test_c_rollout_is_built():
    """The C rollout is what datagen runs; a machine without a C compiler falls back to numpy (set
    LYRN_ALLOW_NUMPY_ROLLOUT=1 there to accept that)."""
    if os.environ.get("LYRN_ALLOW_NUMPY_ROLLOUT") == "1":
        pytest.skip("numpy fallback accepted by LYRN_ALLOW_NUMPY_ROLLOUT=1")
    assert ss.ROLLOUT_BACKEND == "c", "lyrn_train._rollout is not built: pip install -e . with a C compiler"


def _cases(n: int, seed: int = 0):
    """(q0, T_base_goal) pairs: random postures around home (every tenth at the wrist singularity
    q5 = 0), goals tool-down over the table or at random orientations."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        q0 = kin.Q_HOME + rng.normal(0.0, 0.6, 6)
        if i % 10 == 0:
            q0[4] = rng.normal(0.0, 1e-3)
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        if i % 3 == 0:
            T[:3, :3] = exp_se3(np.r_[rng.normal(0.0, 1.5, 3), 0.0, 0.0, 0.0])[:3, :3]
        T[:3, 3] = [rng.uniform(-0.3, 0.3), rng.uniform(0.3, 0.6), rng.uniform(0.0, 0.1)]
        yield q0, T


def _c_control(q, T):
    u = np.zeros(6)
    V = ss._rollout_c.control(np.ascontiguousarray(q, np.float64), np.ascontiguousarray(T, np.float64),
                              ss._C_DH, ss._C_TCP, ss._C_CLF, u)
    return V, u


@needs_c
def test_c_control_equals_clf_control_in_every_branch():
    branches = {"solve": 0, "damped": 0, "clamped": 0}
    for q, T in _cases(300):
        V, u = _c_control(q, T)
        V_ref, u_ref = clf_control(q, T)
        assert abs(V - V_ref) <= 1e-12 * max(1.0, V_ref)
        np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-9)
        s_min = np.linalg.svd(kin.body_jacobian(q, kin.T_FLANGE_TCP), compute_uv=False)[-1]
        branches["damped" if s_min < DEFAULT_CLF.sigma_threshold else "solve"] += 1
        branches["clamped"] += int(np.isclose(np.abs(u_ref).max(), DEFAULT_CLF.u_max))
    assert min(branches.values()) >= 5, branches  # every branch was exercised


@needs_c
def test_c_rollout_equals_numpy_rollout():
    cfg = RolloutConfig()
    rng = np.random.default_rng(1)
    for q0, T in _cases(60, seed=2):
        duration = rng.uniform(0.0, cfg.t_max)
        q_np = ss.rollout(q0, T, duration, cfg, backend="numpy")
        q_c = ss.rollout(q0, T, duration, cfg, backend="c")
        np.testing.assert_allclose(q_c, q_np, rtol=0, atol=1e-10)
    # the gain and step reach the kernel: a faster, coarser rollout is another trajectory, still equal
    fast = RolloutConfig(dt=0.1, gain=2.0)
    q0, T = next(_cases(1, seed=3))
    np.testing.assert_allclose(ss.rollout(q0, T, 3.0, fast, "c"), ss.rollout(q0, T, 3.0, fast, "numpy"),
                               atol=1e-10)
    assert not np.allclose(ss.rollout(q0, T, 3.0, fast, "c"), ss.rollout(q0, T, 3.0, cfg, "c"), atol=1e-3)


@needs_c
def test_c_rollout_leaves_its_input_alone_and_zero_steps_is_the_start():
    q0, T = next(_cases(1, seed=4))
    before = q0.copy()
    np.testing.assert_array_equal(ss.rollout(q0, T, 0.0, RolloutConfig(), "c"), q0)
    ss.rollout(q0, T, 5.0, RolloutConfig(), "c")
    np.testing.assert_array_equal(q0, before)


@needs_c
def test_c_kernel_refuses_wrong_buffers():
    q, T = next(_cases(1))
    u = np.zeros(6)
    with pytest.raises(ValueError, match="T_goal must hold 16"):
        ss._rollout_c.control(q, T[:3], ss._C_DH, ss._C_TCP, ss._C_CLF, u)
    with pytest.raises(ValueError, match="u_out must hold 6"):
        ss._rollout_c.control(q, T, ss._C_DH, ss._C_TCP, ss._C_CLF, np.zeros(5))
    with pytest.raises(BufferError):
        ss._rollout_c.rollout(q.tobytes(), T, ss._C_DH, ss._C_TCP, ss._C_CLF, ss._C_QD_MAX, 3, 0.05, 1.0)


def test_unknown_backend_is_refused():
    q, T = next(_cases(1))
    with pytest.raises(ValueError, match="backend"):
        ss.rollout(q, T, 1.0, RolloutConfig(), backend="fortran")


@needs_c
def test_both_backends_write_the_same_dataset(tmp_path):
    """Images, targets, poses and masks bit for bit; J^T Q J (computed from q, which the two rollouts
    reach to rounding) within float32 rounding of its near-zero entries."""
    pytest.importorskip("pybullet")
    import json
    from pathlib import Path

    from lyrn_train.datagen import DatagenConfig, generate

    class NumpySampler(ss.SceneSampler):
        def __init__(self, cfg):
            super().__init__(cfg)
            self.rollout_backend = "numpy"

    cfg = DatagenConfig(preset="tiny", scenes=6, samples_per_scene=3, scenes_per_shard=3, seed=11,
                        mugs=(1, 3))
    generate(cfg, tmp_path / "c", workers=1, progress=False)
    generate(cfg, tmp_path / "np", workers=1, progress=False, sampler_cls=NumpySampler)

    def load(d):
        m = json.loads((Path(d) / "manifest.json").read_text())
        shards = [np.load(Path(d) / s["name"], allow_pickle=False) for s in m["shards"]]
        return {k: np.concatenate([z[k] for z in shards]) for k in shards[0].files}

    a, b = load(tmp_path / "c"), load(tmp_path / "np")
    assert sorted(a) == sorted(b) and len(a["q"]) == 18
    for k in a:
        if k == "JtQJ":
            np.testing.assert_allclose(a[k], b[k], rtol=1e-6, atol=1e-12)
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
