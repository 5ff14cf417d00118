"""Target selection on one output grid (paper, section V): cells with IoC > threshold, affinity
propagation over their ``(V, u)`` 7-vectors, per-cluster means, the cluster with the smallest V, and the
target hysteresis (``keep_target``) that keeps following the cluster followed last frame."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lyrn_runtime.cluster import affinity_propagation_result


@dataclass(frozen=True)
class Selection:
    """Result of threshold + clustering + min-V selection on one output grid."""

    cells: np.ndarray  # (n, 2) (row, col) of cells with IoC > threshold
    labels: np.ndarray  # (n,) cluster of each kept cell
    cluster_V: np.ndarray  # (M,) mean V
    cluster_u: np.ndarray  # (M, 6) mean u, rad/s
    chosen: int | None  # argmin of rank (cluster_V when ioc_power = 0), None when n = 0
    centroids: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (M, 2) mean (row, col), cells
    cluster_ioc: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,) mean IoC of the kept cells
    rank: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,) V units: what chosen minimises


#: Affinity-propagation damping used by the policy. scikit-learn's default 0.5 oscillates on the tight
#: groups of >= 40 near-identical cells a mug produces (200 iterations, 16 clusters for 3 groups,
#: measured); 0.6 converges in ~25 iterations to the 3 groups. ``max_iter`` bounds the latency.
AP_DAMPING = 0.6
AP_MAX_ITER = 100
#: A frame whose clustering does not converge at ``AP_DAMPING`` within ``AP_MAX_ITER`` is clustered again at
#: this damping. Non-convergence leaves the oscillating exemplars of the last iteration, and the min-V
#: choice then picks a fragment of a mug: 22 clusters for 3 mugs' 44 cells, in 315 of 750 frames of one
#: 3-mug table3 trajectory (IoC tower edge-tower5, trajectory 138, a timeout 1.9 cm off); at 0.8 all 315
#: converge, to 3 clusters in 35 iterations (median). Converged frames are unchanged.
AP_RETRY_DAMPING = 0.8


def confidence_rank(cluster_V: np.ndarray, cluster_ioc: np.ndarray, power: float) -> np.ndarray:
    """The clusters' ranking values (M,), V units: ``V / ioc**power`` for V >= 0, and for the small
    negative V a learned head gives at a goal ``V + |V| (ioc**-power - 1)``: either way a lower mean IoC
    raises the value, by the same amount ``|V| (ioc**-power - 1)``. ``power`` = 0 is V itself (the
    paper's min-V rule). ``cluster_V``, ``cluster_ioc`` (M,); IoC in (0, 1]."""
    V = np.asarray(cluster_V, np.float64)
    if power == 0.0:
        return V
    ioc = np.clip(np.asarray(cluster_ioc, np.float64), 1e-3, 1.0)
    return V + np.abs(V) * (ioc ** -power - 1.0)


def select_target(
    ioc: np.ndarray,
    V: np.ndarray,
    u: np.ndarray,
    threshold: float,
    damping: float = AP_DAMPING,
    max_iter: int = AP_MAX_ITER,
    position_weight: float = 0.0,
    preference_scale: float = 1.0,
    keep: np.ndarray | None = None,
    retry_damping: float | None = AP_RETRY_DAMPING,
    ioc_power: float = 0.0,
) -> Selection:
    """Keep cells with ``ioc > threshold``, cluster their ``(V, u)`` 7-vectors by affinity propagation,
    average each cluster and choose the one with the smallest mean V. ``ioc``, ``V`` (S, S), ``u`` (S, S, 6).
    If affinity propagation finds no exemplar (non-convergence), every cell is its own cluster.
    ``position_weight`` > 0 appends ``position_weight * (row, col)`` (grid cells) to the clustered vectors
    (9-vectors), so that two adjacent mugs with similar (V, u) are less likely to share a cluster; 0 is
    the paper's 7-vector. The means are of (V, u) either way. ``preference_scale`` multiplies affinity
    propagation's median preference (1: the paper's; below 1: more, smaller clusters). ``keep`` (S, S)
    bool: the mask ``ioc > threshold`` when the caller already computed it. ``retry_damping``: the damping
    of a second clustering when the first does not converge (kept if it converges; None: no retry).
    ``ioc_power`` > 0 chooses by ``confidence_rank`` (V raised by the cluster's mean IoC) instead of V."""
    rows, cols = np.nonzero(ioc > threshold if keep is None else keep)
    n = rows.size
    if n == 0:
        return Selection(
            np.zeros((0, 2), np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 6)), None,
            np.zeros((0, 2)), np.zeros(0), np.zeros(0),
        )
    X = np.empty((n, 9 if position_weight > 0.0 else 7))
    X[:, 0] = V[rows, cols]
    X[:, 1:7] = u[rows, cols]
    if position_weight > 0.0:
        X[:, 7] = position_weight * rows
        X[:, 8] = position_weight * cols
    ap = affinity_propagation_result(X, damping=damping, max_iter=max_iter, preference_scale=preference_scale)
    if not ap.converged and retry_damping is not None and retry_damping != damping:
        again = affinity_propagation_result(X, damping=retry_damping, max_iter=max_iter,
                                            preference_scale=preference_scale)
        ap = again if again.converged else ap
    labels = ap.labels
    if labels.size and labels[0] < 0:
        labels = np.arange(n)
    M = int(labels.max()) + 1
    onehot = (labels[None, :] == np.arange(M)[:, None]).astype(np.float64)  # (M, n)
    counts = onehot.sum(axis=1, keepdims=True)
    means = (onehot @ X[:, :7]) / counts  # (M, 7)
    cells = np.stack([rows, cols], 1).astype(np.int64)
    centroids = (onehot @ cells) / counts  # (M, 2) grid cells
    cluster_ioc = (onehot @ ioc[rows, cols].astype(np.float64)) / counts[:, 0]  # (M,)
    rank = confidence_rank(means[:, 0], cluster_ioc, ioc_power)
    chosen = int(np.argmin(rank))
    return Selection(cells, labels, means[:, 0], means[:, 1:], chosen, centroids, cluster_ioc, rank)


def keep_target(
    cluster_V: np.ndarray,
    centroids: np.ndarray,
    prev: np.ndarray | None,
    radius: float,
    ratio: float,
    margin: float,
) -> int:
    """Target hysteresis: the cluster to follow, given the centroid ``prev`` (2,) (grid cells) of the one
    followed last frame. The cluster whose centroid is nearest ``prev``, if within ``radius`` cells and
    its V is at most ``ratio * |V_min| + margin`` above the minimum; otherwise the min-V cluster.
    ``cluster_V`` (M,), ``centroids`` (M, 2), M >= 1. The policy passes ``Selection.rank``, which is V
    unless ``ControlConfig.ioc_power`` > 0: the band and the choice then both read the rank (keeping a
    followed target by V alone and choosing new ones by rank lost as many look-alike scenes as it gained).
    """
    best = int(np.argmin(cluster_V))
    if prev is None:
        return best
    d = np.hypot(centroids[:, 0] - prev[0], centroids[:, 1] - prev[1])
    k = int(np.argmin(d))
    if d[k] <= radius and cluster_V[k] <= cluster_V[best] + ratio * abs(cluster_V[best]) + margin:
        return k
    return best
