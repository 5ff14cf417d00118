import os
import warnings

import numpy as np
import pytest

from lyrn_runtime import cluster
from lyrn_runtime.cluster import affinity_propagation, affinity_propagation_result

#: both message-passing loops where the C one is built (the numpy one always)
BACKENDS = ["numpy"] + (["c"] if cluster.BACKEND == "c" else [])

sklearn_cluster = pytest.importorskip("sklearn.cluster")


def _sk(X, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sklearn_cluster.AffinityPropagation(random_state=0, **kw).fit(X)


def test_c_backend_is_built():
    """The C loop is what ships; a machine without a C compiler falls back to numpy (set
    LYRN_ALLOW_NUMPY_AP=1 there to accept that)."""
    if os.environ.get("LYRN_ALLOW_NUMPY_AP") == "1":
        pytest.skip("numpy fallback accepted by LYRN_ALLOW_NUMPY_AP=1")
    assert cluster.BACKEND == "c", "lyrn_runtime._ap is not built: pip install -e . with a C compiler"


@pytest.mark.skipif(cluster.BACKEND != "c", reason="C loop not built")
def test_c_and_numpy_loops_agree_exactly():
    """Same exemplars, convergence flag and iteration count on random similarity matrices (noise added as
    in production), at several dampings, including runs cut off by max_iter."""
    rng = np.random.default_rng(7)
    for trial in range(300):
        n = int(rng.integers(2, 61))
        k = int(rng.integers(1, 6))
        spread = rng.choice([0.02, 0.3, 1.0])
        X = rng.normal(0, 1, (k, 7))[rng.integers(0, k, n)] + rng.normal(0, spread, (n, 7))
        S = cluster.neg_sq_euclidean(X)
        np.fill_diagonal(S, np.median(S))
        S += (cluster._EPS * S + cluster._TINY * 100.0) * cluster._tie_break_pattern(n)
        damping = float(rng.choice([0.5, 0.6, 0.75, 0.9]))
        max_iter = int(rng.choice([5, 20, 200]))
        E_c, conv_c, it_c = cluster._iterate_c(S.copy(), damping, max_iter, 15)
        E_n, conv_n, it_n = cluster._iterate_numpy(S.copy(), damping, max_iter, 15)
        assert (conv_c, it_c) == (conv_n, it_n), trial
        assert np.array_equal(E_c, E_n), trial


@pytest.mark.skipif(cluster.BACKEND != "c", reason="C loop not built")
def test_c_and_numpy_paths_agree_exactly():
    """The one C call (median preference, all-equal case, noise, message passing, assignment) against the
    numpy path: the same labels, exemplars, convergence flag and iteration count, on clustered, coarsely
    rounded (tied) and identical points, with and without a given preference or a scaled median."""
    rng = np.random.default_rng(11)
    for trial in range(400):
        n = int(rng.integers(1, 61))
        k = int(rng.integers(1, 6))
        X = rng.normal(0, 1, (k, 7))[rng.integers(0, k, n)] + rng.normal(0, rng.choice([0.0, 0.02, 0.3, 1.0]),
                                                                       (n, 7))
        if trial % 5 == 0:
            X = np.round(X, 1)
        kw = dict(damping=float(rng.choice([0.5, 0.6, 0.9])), max_iter=int(rng.choice([5, 100, 200])),
                  preference_scale=float(rng.choice([0.5, 1.0, 2.0])),
                  preference=None if trial % 4 else float(-5 * rng.random()))
        a = affinity_propagation_result(X, backend="c", **kw)
        b = affinity_propagation_result(X, backend="numpy", **kw)
        assert (a.converged, a.n_iter) == (b.converged, b.n_iter), trial
        assert np.array_equal(a.labels, b.labels) and np.array_equal(a.exemplars, b.exemplars), trial
        assert a.labels.dtype == b.labels.dtype == np.int64


@pytest.mark.skipif(cluster.BACKEND != "c", reason="C loop not built")
def test_c_cluster_rejects_bad_buffers():
    S, P, L = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3, np.int64)
    with pytest.raises(ValueError):
        cluster._ap_c.cluster(S, P, L, np.zeros(2, np.int64), 3, np.nan, 1.0, 0.5, 10, 5)  # exemplars short
    with pytest.raises(ValueError):
        cluster._ap_c.cluster(S, np.zeros((2, 2)), L, L.copy(), 3, np.nan, 1.0, 0.5, 10, 5)  # P too small
    with pytest.raises(ValueError):
        cluster._ap_c.cluster(S, P, L, L.copy(), 3, np.nan, 1.0, 1.0, 10, 5)  # damping
    with pytest.raises(TypeError):
        cluster._ap_c.cluster(S.tobytes(), P, L, L.copy(), 3, np.nan, 1.0, 0.5, 10, 5)  # S read only


@pytest.mark.skipif(cluster.BACKEND != "c", reason="C loop not built")
def test_c_loop_rejects_bad_buffers():
    S = np.zeros((3, 3))
    with pytest.raises(ValueError):
        cluster._ap_c.iterate(S, np.zeros(2, np.uint8), 3, 0.5, 10, 5)  # E too short
    with pytest.raises(ValueError):
        cluster._ap_c.iterate(S, np.zeros(3, np.uint8), 4, 0.5, 10, 5)  # S too small for n
    with pytest.raises(ValueError):
        cluster._ap_c.iterate(S, np.zeros(3, np.uint8), 3, 0.2, 10, 5)  # damping
    with pytest.raises(TypeError):
        cluster._ap_c.iterate(S, b"abc", 3, 0.5, 10, 5)  # E read only
    with pytest.raises(ValueError):
        affinity_propagation_result(np.zeros((3, 7)), backend="fortran")


@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_sklearn_randomised(backend):
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(120):
        n, k = int(rng.integers(3, 51)), int(rng.integers(1, 5))
        X = rng.normal(0, 1, (k, 7))[rng.integers(0, k, n)] + rng.normal(
            0, rng.choice([0.05, 0.3, 1.0]), (n, 7)
        )
        ap = _sk(X)
        if ap.n_iter_ >= 200:
            continue
        r = affinity_propagation_result(X, backend=backend)
        labels, ex = r.labels, r.exemplars
        assert np.array_equal(labels, ap.labels_)
        assert np.array_equal(ex, ap.cluster_centers_indices_)
        checked += 1
    assert checked > 100


@pytest.mark.parametrize("damping,pref", [(0.7, None), (0.5, -2.0), (0.9, -50.0)])
def test_matches_sklearn_parameters(damping, pref):
    rng = np.random.default_rng(1)
    X = rng.normal(0, 1, (30, 7))
    ap = _sk(X, damping=damping, preference=pref)
    labels, ex = affinity_propagation(X, damping=damping, preference=pref)
    if ap.n_iter_ < 200:
        assert np.array_equal(labels, ap.labels_) and np.array_equal(ex, ap.cluster_centers_indices_)


@pytest.mark.parametrize("scale", [0.2, 0.5, 2.0])
def test_preference_scale_is_a_scaled_median(scale):
    from sklearn.metrics import euclidean_distances

    rng = np.random.default_rng(4)
    X = rng.normal(0, 1, (3, 7))[rng.integers(0, 3, 30)] + rng.normal(0, 0.3, (30, 7))
    pref = scale * float(np.median(-euclidean_distances(X, squared=True)))
    ap = _sk(X, preference=pref)
    assert ap.n_iter_ < 200
    r = affinity_propagation_result(X, preference_scale=scale)
    assert np.array_equal(r.labels, ap.labels_)
    assert np.array_equal(r.labels, affinity_propagation_result(X, preference=pref).labels)


def test_edge_cases():
    l, e = affinity_propagation(np.zeros((0, 7)))
    assert l.shape == (0,) and e.shape == (0,)
    l, e = affinity_propagation(np.ones((1, 7)))
    assert l.tolist() == [0] and e.tolist() == [0]
    X2 = np.array([[0.0] * 7, [1.0] * 7])
    l, e = affinity_propagation(X2)
    assert l.tolist() == list(_sk(X2).labels_) == [0, 1]
    same = np.ones((6, 7))
    l, e = affinity_propagation(same)
    assert l.tolist() == [0] * 6 and e.tolist() == [0]
    assert l.tolist() == list(_sk(same).labels_)


def test_deterministic_and_nonconvergence_documented():
    X = np.repeat(np.random.default_rng(2).normal(0, 1, (3, 7)), 17, 0)[:50]
    X = X + np.random.default_rng(3).normal(0, 0.05, X.shape)
    a = affinity_propagation_result(X, max_iter=20)
    b = affinity_propagation_result(X, max_iter=20)
    assert np.array_equal(a.labels, b.labels) and not a.converged and a.n_iter == 20
    assert a.labels.shape == (50,) and (a.exemplars.size == 0) == (a.labels[0] == -1)


def test_bad_input():
    with pytest.raises(ValueError):
        affinity_propagation(np.full((3, 7), np.nan))
    with pytest.raises(ValueError):
        affinity_propagation(np.zeros(7))
    with pytest.raises(ValueError):
        affinity_propagation(np.zeros((3, 7)), damping=0.2)


def _reference_messages(S, damping, max_iter, convergence_iter):
    """scikit-learn's message passing transcribed (argmax and fancy indexing), without the final step."""
    n = S.shape[0]
    A, R = np.zeros((n, n)), np.zeros((n, n))
    ind = np.arange(n)
    e = np.zeros((n, convergence_iter))
    for it in range(max_iter):
        tmp = A + S
        I = np.argmax(tmp, axis=1)
        Y = tmp[ind, I]
        tmp[ind, I] = -np.inf
        Y2 = np.max(tmp, axis=1)
        tmp = S - Y[:, None]
        tmp[ind, I] = S[ind, I] - Y2
        R = R * damping + tmp * (1 - damping)
        tmp = np.maximum(R, 0)
        tmp.flat[:: n + 1] = R.flat[:: n + 1]
        tmp -= np.sum(tmp, axis=0)
        dA = np.diag(tmp).copy()
        tmp.clip(0, np.inf, tmp)
        tmp.flat[:: n + 1] = dA
        A = A * damping - tmp * (1 - damping)
        E = (np.diag(A) + np.diag(R)) > 0
        e[:, it % convergence_iter] = E
        if it >= convergence_iter:
            se = np.sum(e, axis=1)
            if np.sum((se == convergence_iter) + (se == 0)) == n and np.sum(E) > 0:
                break
    return np.flatnonzero(E), it + 1


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", range(8))
def test_message_passing_exact_with_tied_maxima(seed, backend):
    """Integer similarities without tie-breaking noise: rows of A + S tie exactly, the case the masked
    row-maximum update must mend. Iteration count and result equal the transcribed reference's."""
    from lyrn_runtime.cluster import _assign

    rng = np.random.default_rng(seed)
    n = int(rng.integers(4, 30))
    S = -rng.integers(0, 4, (n, n)).astype(np.float64)
    S = np.minimum(S, S.T)
    np.fill_diagonal(S, float(np.median(S)))
    off = S + np.diag(np.full(n, -np.inf))
    assert np.any(np.sum(off == off.max(axis=1, keepdims=True), axis=1) >= 2)  # ties at iteration 0
    raw_ref, it_ref = _reference_messages(S.copy(), 0.6, 60, 15)
    iterate = cluster._iterate_c if backend == "c" else cluster._iterate_numpy
    E, _, it = iterate(S.copy(), 0.6, 60, 15)
    labels, exemplars = _assign(S, np.flatnonzero(E))
    labels_ref, exemplars_ref = _assign(S, raw_ref)
    assert it == it_ref
    assert np.array_equal(labels, labels_ref) and np.array_equal(exemplars, exemplars_ref)
