"""Wilson intervals and the exact McNemar test against scipy's binomial test."""

import numpy as np
import pytest
from scipy.stats import binomtest

from lyrn_train.stats import mcnemar, wilson_interval


@pytest.mark.parametrize("k,n", [(0, 10), (10, 10), (75, 80), (375, 400), (1, 3), (40, 40)])
def test_wilson_matches_scipy(k, n):
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(wilson_interval(k, n), (100 * ci.low, 100 * ci.high), atol=1e-9)


def test_wilson_edge_cases():
    assert wilson_interval(0, 0) == (0.0, 100.0)
    with pytest.raises(ValueError):
        wilson_interval(5, 4)


def test_mcnemar_counts_and_p_value_match_the_binomial_test():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.random(80) < 0.9
        b = a.copy()
        flip = rng.random(80) < 0.1
        b[flip] = ~b[flip]
        c = mcnemar(list(a), list(b))
        only_a, only_b = int(np.sum(a & ~b)), int(np.sum(b & ~a))
        assert (c.a_only, c.b_only, c.n) == (only_a, only_b, 80)
        assert c.difference_points == pytest.approx(100 * (b.sum() - a.sum()) / 80)
        want = binomtest(min(only_a, only_b), only_a + only_b, 0.5).pvalue if only_a + only_b else 1.0
        assert c.p_value == pytest.approx(want, rel=1e-9)
    same = mcnemar([True, False], [True, False])
    assert same.p_value == 1.0 and "+0.0 points" in same.line()
    with pytest.raises(ValueError, match="same trajectories"):
        mcnemar([True], [True, False])


def test_compare_pairs_two_result_files_by_index(tmp_path):
    import json

    from lyrn_train.compare import compare

    def write(name, wins):
        p = tmp_path / name
        p.write_text(json.dumps({"trajectories": [{"index": i, "success": w} for i, w in enumerate(wins)]}))
        return str(p)

    a = write("a.json", [True, True, False, False, True])
    b = write("b.json", [True, False, True, True])  # index 4 missing: not paired
    r = compare(a, b)
    assert r["paired_trajectories"] == 4 and r["a_only"] == [1] and r["b_only"] == [2, 3]
    assert r["difference_points"] == pytest.approx(25.0)
    assert r["mcnemar_p"] == pytest.approx(binomtest(1, 3, 0.5).pvalue)
