"""Interleaved timing: the Williams order of the settings, pacing, pooled percentiles and paired ratios."""

import time
from collections import Counter

import numpy as np
import pytest

from lyrn_runtime import interleave
from lyrn_runtime.interleave import InterleaveConfig, interleaved, pct_ms, ratio

FAST = InterleaveConfig(blocks=3, warmup=1, settle=0.0, bootstrap=20)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8, 9])
def test_williams_orders_balance_positions_and_predecessors(n):
    rows = interleave.williams_orders(n)
    assert len(rows) == (2 * n if n % 2 else n) and all(sorted(r) == list(range(n)) for r in rows)
    for pos in range(n):  # each setting in each position equally often
        assert len({sum(r[pos] == s for r in rows) for s in range(n)}) == 1
    pairs = Counter((r[i], r[i + 1]) for r in rows for i in range(n - 1))
    assert n == 1 or (len(pairs) == n * (n - 1) and len(set(pairs.values())) == 1)


def test_blocks_follow_the_williams_orders_and_skip_the_warmup():
    order = []

    def fn(name):
        def call(i):
            order.append((name, i))
            return {"t": 1e-3 * (i + 1)}
        return call

    times, load = interleaved({"a": fn("a"), "b": fn("b"), "c": fn("c")}, per_block=2, cfg=FAST)
    firsts = [order[k][0] for k in range(0, len(order), 3)]  # each block: 1 warm-up + 2 timed calls
    names = "abc"
    assert firsts == [names[k] for row in interleave.williams_orders(3)[:3] for k in row]
    assert [len(b) for b in times["a"]["t"]] == [2, 2, 2]
    np.testing.assert_allclose(times["a"]["t"][0], [2e-3, 3e-3])  # call 0 was the warm-up
    assert load["min"] <= load["max"] and set(load) == {"start", "end", "min", "max"}


def test_period_paces_the_calls():
    t0 = time.monotonic()
    interleaved({"a": lambda i: {"t": 0.0}}, per_block=3,
                cfg=InterleaveConfig(blocks=2, warmup=0, settle=0.0, period=0.01))
    assert time.monotonic() - t0 >= 0.04  # 2 blocks of 3 calls, 10 ms between calls within a block


def test_ratio_of_a_uniformly_slower_setting():
    rng = np.random.default_rng(0)
    base = [rng.uniform(1e-3, 2e-3, 50) for _ in range(10)]
    r = ratio(base, [2 * b for b in base], FAST)
    for q in ("p50", "p99"):
        assert r[q]["ratio"] == pytest.approx(2.0) and r[q]["lo"] == pytest.approx(2.0)
        assert r[q]["hi"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="blocks"):
        ratio(base, base[:3], FAST)


def test_pct_ms_pools_the_blocks():
    p = pct_ms([np.full(10, 1e-3), np.full(10, 3e-3)])
    assert p["n"] == 20 and p["p50"] == pytest.approx(2.0) and p["p99"] == pytest.approx(3.0)


def test_config_validates():
    with pytest.raises(ValueError, match="blocks"):
        InterleaveConfig(blocks=1)
    with pytest.raises(ValueError, match="period"):
        InterleaveConfig(period=-1.0)
