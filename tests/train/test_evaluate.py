"""Offline metrics: the per-bin V breakdown against a numpy reference."""

import numpy as np
import torch

from lyrn_train.dataset import LyrnDataset
from lyrn_train.evaluate import V_BIN_EDGES, _binned_V, offline_metrics
from lyrn_train.network import LyrnNet
from lyrn_train.presets import get_preset


def test_binned_V_matches_numpy_digitize():
    rng = np.random.default_rng(0)
    V = np.concatenate([[0.0, 1e-3, 3e-3, 0.1], rng.uniform(0, 0.2, 200)])  # edges included
    V_hat = V * rng.uniform(0.2, 1.5, V.size)
    got = _binned_V(torch.from_numpy(V_hat).float(), torch.from_numpy(V).float())
    b = np.digitize(V.astype(np.float32), np.asarray(V_BIN_EDGES[1:-1], np.float32), right=False)
    for i in range(len(V_BIN_EDGES) - 1):
        m = b == i
        assert got["bin_n"][i] == m.sum()
        np.testing.assert_allclose(got["bin_V"][i], V[m].sum(), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(got["bin_ae"][i], np.abs(V_hat - V)[m].sum(), rtol=1e-5, atol=1e-7)
    assert got["bin_n"][1] >= 1 and V[1] == 1e-3  # a value on an edge opens the upper bin: [lo, hi)


def test_offline_metrics_report_bins_over_kept_cells(tiny_data):
    torch.manual_seed(0)
    model = LyrnNet(get_preset("tiny"))
    ds = LyrnDataset(tiny_data, "val")
    m = offline_metrics(model, ds, batch_size=4)
    n_conf = int((ds.arrays["ioc"] > 0.6).sum())
    assert sum(r["cells"] for r in m["V_by_bin"]) == n_conf > 0
    for r in m["V_by_bin"]:
        if r["cells"]:
            assert r["V_range"][0] <= r["V_mean"] < r["V_range"][1]
            assert abs(r["bias"] - r["V_hat_mean"] / r["V_mean"]) < 1e-6
    assert "V_by_bin" not in offline_metrics(model, ds, batch_size=4, bins=False)


def test_empty_clear_counts_mugless_samples_without_a_kept_cell():
    from lyrn_train.evaluate import _batch_sums, _finish

    B, S = 4, 3
    ioc = torch.zeros(B, S, S)
    ioc[0, 1, 1] = 0.9  # sample 0 holds a mug; 1-3 do not
    out_ioc = torch.zeros(B, S, S)
    out_ioc[1, 0, 0] = 0.7  # a false positive above the runtime's 0.6 on sample 1
    out_ioc[2, 2, 2] = 0.5  # below it on sample 2
    q = torch.zeros(B, 6)
    batch = {"ioc": ioc, "V_cell": torch.zeros(B, S, S), "u_cell": torch.zeros(B, S, S, 6), "q": q,
             "JtQJ": torch.eye(6).expand(B, 6, 6)}
    out = {"ioc": out_ioc, "V": torch.zeros(B, S, S), "u": torch.zeros(B, S, S, 6),
           "V_perturbed": torch.zeros(B, S, S, 6)}
    m = _finish({k: (v if isinstance(v, np.ndarray) else float(v))
                 for k, v in _batch_sums(out, batch, 0.01, bins=False).items()}, B)
    assert m["n_empty"] == 3 and abs(m["empty_clear"] - 2 / 3) < 1e-9
    ioc[:] = 0.9
    m = _finish({k: float(v) for k, v in _batch_sums(out, batch, 0.01, bins=False).items()}, B)
    assert m["n_empty"] == 0 and m["empty_clear"] is None
