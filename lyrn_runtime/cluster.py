"""Affinity propagation (Frey & Dueck 2007) in numpy, for the few (N <= ~50) kept cells of one frame.

Same semantics as scikit-learn's ``AffinityPropagation`` (affinity "euclidean"): similarity
``S_ij = -||x_i - x_j||^2``, default preference = median of S (diagonal zeros included), damped
responsibility/availability updates, convergence when the exemplar set has not changed for
``convergence_iter`` iterations (checked from iteration ``convergence_iter`` on, as scikit-learn does),
the same exemplar refinement and the same gapless label numbering.

Differences, all deliberate:

- scikit-learn adds random noise of relative size ``eps`` to S to break ties (from the global numpy RNG
  by default); here the noise is a fixed pattern: the draws scikit-learn makes with ``random_state=0``.
  Equal inputs give equal outputs, and the labels equal ``AffinityPropagation(random_state=0)``'s
  (tests: randomised inputs where scikit-learn converges). With other seeds scikit-learn itself
  differs on exact ties (for odd N the median preference equals one of the similarities).
- Edge cases return without iterating, all deterministic:
  N = 0 -> ``labels (0,)``, ``exemplars (0,)``; N = 1 -> one cluster;
  all off-diagonal similarities equal (N = 2, all-equal points, ...) -> scikit-learn's rule: every point
  its own cluster if the preference exceeds the similarity, else one cluster with exemplar 0.
- Non-convergence within ``max_iter``: the exemplars of the last iteration are used (scikit-learn does
  the same and warns); if there are none, ``labels`` are all -1 and ``exemplars`` is empty (as
  scikit-learn). ``affinity_propagation_result`` also reports ``converged`` and ``n_iter``; no warnings.

Everything after the similarities (the preference, the all-equal case, the noise, the message passing and
the final assignment) runs in one C call (``lyrn_runtime/_ap.c``, built by ``pip install``; the same
arithmetic in the same order) when that module is importable, else in numpy: 17 numpy calls per
iteration on (N, N) arrays with preallocated buffers (``_iterate_numpy``). ``BACKEND`` says which one
is in use; both give the same exemplars, iteration counts and labels (tested). The numpy loop costs ~20 us
per iteration at any N <= 50, the C loop from about 1 us (N = 5) to 8 us (N = 50); at N = 40 the C call
is 2.4x faster than the C loop with the numpy steps around it (interleaved, measured).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

try:  # the optional C message passing (lyrn_runtime/_ap.c)
    from lyrn_runtime import _ap as _ap_c
except ImportError:  # not built (no C compiler at install time): the numpy loop
    _ap_c = None

#: ``"c"`` when the compiled message passing is importable, else ``"numpy"``.
BACKEND = "c" if _ap_c is not None else "numpy"

_EPS = np.finfo(np.float64).eps
_TINY = np.finfo(np.float64).tiny


@dataclass(frozen=True)
class APResult:
    labels: np.ndarray  # (N,) int64, 0..M-1 (all -1 when no exemplar was found)
    exemplars: np.ndarray  # (M,) int64 indices into X, sorted
    converged: bool
    n_iter: int


def neg_sq_euclidean(X: np.ndarray) -> np.ndarray:
    """(N, D) -> (N, N) ``-||x_i - x_j||^2``, computed as scikit-learn's ``euclidean_distances(squared=True)``
    does (``|x|^2 - 2 x.y + |y|^2``, clipped at 0, exact zero diagonal), so both see the same ties."""
    sq = np.einsum("ij,ij->i", X, X)
    D = -2.0 * (X @ X.T)
    D += sq[:, None]
    D += sq[None, :]
    np.maximum(D, 0.0, out=D)
    np.fill_diagonal(D, 0.0)
    return -D


_PATTERN_N = 64
_pattern_stream: list[np.ndarray] = []  # lazily filled, read-only: a constant, not state


def _tie_break_pattern(n: int) -> np.ndarray:
    """The fixed (n, n) tie-breaking pattern: the first n*n draws of ``RandomState(0).standard_normal``,
    i.e. exactly the noise scikit-learn adds with ``random_state=0``. Deterministic; cached up to N = 64."""
    if n > _PATTERN_N:
        return np.random.RandomState(0).standard_normal((n, n))
    if not _pattern_stream:
        stream = np.random.RandomState(0).standard_normal(_PATTERN_N * _PATTERN_N)
        stream.flags.writeable = False
        _pattern_stream.append(stream)
    return _pattern_stream[0][: n * n].reshape(n, n)


def _equal_case(S: np.ndarray, preference: float) -> APResult | None:
    n = S.shape[0]
    off = S[~np.eye(n, dtype=bool)]
    if n > 1 and not np.all(off == off[0]):
        return None
    if n > 1 and preference > off[0]:  # every point its own exemplar
        return APResult(np.arange(n), np.arange(n), True, 0)
    return APResult(np.zeros(n, dtype=np.int64), np.zeros(1, dtype=np.int64), True, 0)


def affinity_propagation_result(
    X: np.ndarray,
    damping: float = 0.5,
    preference: float | None = None,
    max_iter: int = 200,
    convergence_iter: int = 15,
    backend: str | None = None,
    preference_scale: float = 1.0,
) -> APResult:
    """Cluster the rows of ``X`` (N, D); see the module docstring for semantics and edge cases.
    ``backend``: ``"c"``, ``"numpy"`` or None (``BACKEND``). ``preference_scale`` multiplies the default
    (median) preference; it is ignored when ``preference`` is given."""
    backend = BACKEND if backend is None else backend
    if backend not in ("c", "numpy"):
        raise ValueError(f"backend must be 'c' or 'numpy', got {backend!r}")
    if backend == "c" and _ap_c is None:
        raise RuntimeError("the C affinity propagation (lyrn_runtime._ap) is not built; reinstall with a "
                           "C compiler, or use backend='numpy'")
    if not 0.5 <= damping < 1.0:
        raise ValueError(f"damping must be in [0.5, 1), got {damping}")
    if max_iter < 1 or convergence_iter < 1:
        raise ValueError(f"max_iter and convergence_iter must be >= 1, got {max_iter}, {convergence_iter}")
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X must have shape (N, D), got {X.shape}")
    n = X.shape[0]
    if n == 0:
        return APResult(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), True, 0)
    if not np.all(np.isfinite(X)):
        raise ValueError("X contains NaN or inf")
    S = neg_sq_euclidean(X)
    if backend == "c":
        return _cluster_c(S, preference, preference_scale, damping, max_iter, convergence_iter)
    pref = preference_scale * float(np.median(S)) if preference is None else float(preference)
    eq = _equal_case(S, pref)
    if eq is not None:
        return eq
    np.fill_diagonal(S, pref)
    S += (_EPS * S + _TINY * 100.0) * _tie_break_pattern(n)
    iterate = _iterate_c if backend == "c" else _iterate_numpy
    E, converged, n_iter = iterate(S, damping, max_iter, convergence_iter)
    labels, exemplars = _assign(S, np.flatnonzero(E))
    return APResult(labels, exemplars, converged, n_iter)


def affinity_propagation(
    X: np.ndarray,
    damping: float = 0.5,
    preference: float | None = None,
    max_iter: int = 200,
    convergence_iter: int = 15,
) -> tuple[np.ndarray, np.ndarray]:
    """``(labels (N,), exemplar_indices (M,))`` of the rows of ``X`` (N, D), as scikit-learn's
    ``AffinityPropagation(damping, preference, max_iter, convergence_iter).fit(X)`` gives
    ``(labels_, cluster_centers_indices_)``."""
    r = affinity_propagation_result(X, damping, preference, max_iter, convergence_iter)
    return r.labels, r.exemplars


def _diag_view(M: np.ndarray) -> np.ndarray:
    """A writable (n,) view of the diagonal of a C-contiguous (n, n) float64 array."""
    n = M.shape[0]
    return np.lib.stride_tricks.as_strided(M, shape=(n,), strides=((n + 1) * M.itemsize,))


def _iterate_c(S: np.ndarray, damping: float, max_iter: int, convergence_iter: int):
    """``(E (N,) bool: the exemplars of the last iteration, converged, n_iter)`` from the C loop."""
    n = S.shape[0]
    E = np.zeros(n, dtype=np.uint8)
    converged, n_iter = _ap_c.iterate(np.ascontiguousarray(S, dtype=np.float64), E, n, damping, max_iter,
                                      convergence_iter)
    return E.view(bool), converged, n_iter


def _cluster_c(S: np.ndarray, preference: float | None, preference_scale: float, damping: float,
               max_iter: int, convergence_iter: int) -> APResult:
    """Everything after the similarities ``S`` (N, N) (overwritten) in one C call: the same preference,
    all-equal case, noise, message passing and assignment as the numpy path, in the same arithmetic."""
    n = S.shape[0]
    labels, exemplars = np.empty(n, np.int64), np.empty(n, np.int64)
    pref = np.nan if preference is None else float(preference)
    converged, n_iter, m = _ap_c.cluster(S, _tie_break_pattern(n), labels, exemplars, n, pref,
                                         float(preference_scale), damping, max_iter, convergence_iter)
    return APResult(labels, exemplars[:m], bool(converged), n_iter)


def _iterate_numpy(S: np.ndarray, damping: float, max_iter: int, convergence_iter: int):
    """scikit-learn's damped message passing. For N <= 50 the cost is the number of numpy calls, not the
    arithmetic, so each iteration is 17 numpy calls on preallocated buffers: the row maximum's special case
    by ``where=`` masks instead of argmax and fancy indexing (a tied maximum, where scikit-learn's second
    maximum equals the maximum, is detected by one count and mended), strided views of the
    diagonals instead of copies, and the availability's diagonal cases folded into one masked ``maximum``
    and one masked ``minimum``. The arithmetic, and its order, is scikit-learn's."""
    n = S.shape[0]
    keep, new = damping, 1.0 - damping
    A, R, tmp = np.zeros((n, n)), np.zeros((n, n)), np.empty((n, n))
    A_d, R_d = _diag_view(A), _diag_view(R)
    # masks: max(R, 0) off the diagonal but R itself on it; min(., 0) off the diagonal, unclipped on it
    floor = np.zeros((n, n))
    np.fill_diagonal(floor, -np.inf)
    ceil = np.zeros((n, n))
    np.fill_diagonal(ceil, np.inf)
    Y, Y2 = np.empty((n, 1)), np.empty((n, 1))  # row max and second max of A + S, as columns
    Y_flat, Y2_flat = Y.reshape(-1), Y2.reshape(-1)
    col, E_val = np.empty((1, n)), np.empty(n)
    top = np.empty((n, n), dtype=bool)
    add, sub, maximum, minimum = np.add, np.subtract, np.maximum, np.minimum
    mul, greater, equal, copyto = np.multiply, np.greater, np.equal, np.copyto
    rowmax, col_sum, count_nonzero = tmp.max, np.add.reduce, np.count_nonzero
    E = np.zeros(n, dtype=bool)
    E_prev = b""
    stable = 0  # consecutive iterations with an unchanged exemplar set
    converged = False
    for it in range(max_iter):
        # responsibilities: r(i,k) = s(i,k) - max_{k' != k} (a(i,k') + s(i,k'))
        add(A, S, out=tmp)
        rowmax(axis=1, out=Y_flat)
        equal(tmp, Y, out=top)  # each row's maximal entries
        copyto(tmp, -np.inf, where=top)
        rowmax(axis=1, out=Y2_flat)  # the largest value below each row's maximum
        if count_nonzero(top) != n:  # a tied maximum: there the second largest is the maximum itself
            tie = top.sum(axis=1) > 1
            Y2[tie] = Y[tie]
        sub(S, Y, out=tmp)
        sub(S, Y2, out=tmp, where=top)
        mul(tmp, new, out=tmp)
        mul(R, keep, out=R)
        add(R, tmp, out=R)
        # availabilities: a(i,k) = min(0, r(k,k) + sum_{i' not in {i,k}} max(0, r(i',k))),
        # a(k,k) = sum_{i' != k} max(0, r(i',k))
        maximum(R, floor, out=tmp)  # max(0, r) off the diagonal, r(k,k) on it
        col_sum(tmp, axis=0, out=col[0])
        sub(col, tmp, out=tmp)  # a before the clip
        minimum(tmp, ceil, out=tmp)
        mul(tmp, new, out=tmp)
        mul(A, keep, out=A)
        add(A, tmp, out=A)
        add(A_d, R_d, out=E_val)
        greater(E_val, 0.0, out=E)
        E_bytes = E.tobytes()
        stable = stable + 1 if E_bytes == E_prev else 0
        E_prev = E_bytes
        if it >= convergence_iter and stable >= convergence_iter - 1 and E.any():
            converged = True
            break
    return E, converged, it + 1


def _assign(S: np.ndarray, I: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """scikit-learn's final step: assign to the most similar exemplar, refine each cluster's exemplar to
    the member maximising the summed similarity of its members, re-assign, number labels 0..M-1."""
    n, K = S.shape[0], I.size
    if K == 0:
        return np.full(n, -1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    c = S[:, I].argmax(axis=1)
    c[I] = np.arange(K)
    onehot = c[None, :] == np.arange(K)[:, None]  # (K, N): member j of cluster k
    # (K, N): the sum over members i of S[i, j], in row order as scikit-learn's np.sum(axis=0) (a matrix
    # product sums in another order, and a near tie can then pick another exemplar)
    score = np.stack([np.add.reduce(S[m], axis=0) for m in onehot])
    score[~onehot] = -np.inf
    I = score.argmax(axis=1)
    c = S[:, I].argmax(axis=1)
    c[I] = np.arange(K)
    labels = I[c]
    exemplars = np.unique(labels)
    return np.searchsorted(exemplars, labels).astype(np.int64), exemplars.astype(np.int64)
