"""Interleaved timing: several settings timed in one run, in alternating blocks, so that a change of machine
load during the run reaches every setting alike and the ratios between settings survive it where absolute
times do not. The order of the settings in successive rounds follows a Williams design (each setting
first, last and right after each other setting equally often), so no setting always inherits the state
the same predecessor leaves (its parked or spinning threads, the caches). Ratios come with a paired
bootstrap over blocks."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class InterleaveConfig:
    """How ``interleaved`` alternates the settings and how ``ratio`` bounds their ratios."""

    blocks: int = 20  # blocks per setting; round b runs each setting once, in williams_orders' row b
    warmup: int = 5  # untimed calls at the start of each block (parked threads wake, caches refill)
    settle: float = 0.02  # s of sleep before each block, so the previous setting's spinning threads park
    period: float = 0.0  # s from one call's start to the next within a block; 0 = back to back
    bootstrap: int = 1000  # resamples of the blocks for the ratio intervals
    level: float = 0.9  # two-sided level of the ratio intervals

    def __post_init__(self):
        for name, v, lo, hi in (("blocks", self.blocks, 2, 10**5), ("warmup", self.warmup, 0, 10**4),
                                ("bootstrap", self.bootstrap, 10, 10**6)):
            if not lo <= v <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v}")
        if not 0.0 <= self.settle <= 1.0:
            raise ValueError(f"settle must be in [0, 1] s, got {self.settle}")
        if not 0.0 <= self.period <= 1.0:
            raise ValueError(f"period must be in [0, 1] s, got {self.period}")
        if not 0.5 <= self.level < 1.0:
            raise ValueError(f"level must be in [0.5, 1), got {self.level}")


def williams_orders(n: int) -> list[list[int]]:
    """Orders of ``n`` settings, one per round (``n`` rounds, ``2n`` when ``n`` is odd), in which every
    setting holds each position, and follows every other setting, equally often."""
    first, lo, hi = [0], 1, n - 1
    while len(first) < n:
        first.append(lo)
        lo += 1
        if len(first) < n:
            first.append(hi)
            hi -= 1
    rows = [[(x + i) % n for x in first] for i in range(n)]
    return rows + ([row[::-1] for row in rows] if n % 2 else [])


def interleaved(fns: Mapping[str, Callable[[int], Mapping[str, float]]], per_block: int,
                cfg: InterleaveConfig = InterleaveConfig()) -> tuple[dict, dict]:
    """Call each ``fns[name](i)`` (i = 0, 1, ...: the call's index in that setting; it returns named
    durations in s) ``per_block`` times per block, after ``cfg.warmup`` untimed calls. Returns
    ``(times, load)``: ``times[name][key]`` is a list of one (per_block,) array per block, and ``load``
    the 1-minute load average at the start, the end and its min / max over the blocks."""
    names = list(fns)
    orders = williams_orders(len(names))
    times: dict[str, dict[str, list[np.ndarray]]] = {n: {} for n in names}
    calls = dict.fromkeys(names, 0)
    loads = [os.getloadavg()[0]]
    for b in range(cfg.blocks):
        for n in (names[k] for k in orders[b % len(orders)]):
            time.sleep(cfg.settle)
            rows = []
            t_next = time.monotonic()
            for j in range(cfg.warmup + per_block):
                if cfg.period > 0.0:
                    time.sleep(max(0.0, t_next - time.monotonic()))
                    t_next = max(t_next + cfg.period, time.monotonic())
                d = fns[n](calls[n])
                calls[n] += 1
                if j >= cfg.warmup:
                    rows.append(d)
            for k in rows[0]:
                times[n].setdefault(k, []).append(np.array([r[k] for r in rows]))
        loads.append(os.getloadavg()[0])
    load = {"start": loads[0], "end": loads[-1], "min": min(loads), "max": max(loads)}
    return times, load


def pct_ms(blocks: list[np.ndarray]) -> dict:
    """p50 / p99 (ms) and count of the pooled blocks (s)."""
    a = 1e3 * np.concatenate(blocks)
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "n": int(a.size)}


def ratio(base: list[np.ndarray], other: list[np.ndarray], cfg: InterleaveConfig = InterleaveConfig(),
          seed: int = 0) -> dict:
    """``{"p50": {"ratio", "lo", "hi"}, "p99": {...}}``: pooled percentile of ``other`` over that of
    ``base`` (lists of per-block arrays, same block count) with a ``cfg.level`` interval from resampling
    the blocks with replacement, the same blocks for both (the pairing the interleaving gives)."""
    if len(base) != len(other):
        raise ValueError(f"base has {len(base)} blocks, other {len(other)}")
    qs = np.array([50.0, 99.0])

    def pooled(blocks, idx):
        return np.percentile(np.concatenate([blocks[i] for i in idx]), qs)

    everything = np.arange(len(base))
    r0 = pooled(other, everything) / pooled(base, everything)
    rng = np.random.default_rng(seed)
    draws = np.array([pooled(other, idx) / pooled(base, idx)
                      for idx in rng.integers(0, len(base), (cfg.bootstrap, len(base)))])
    tail = 50.0 * (1.0 - cfg.level)
    lo, hi = np.percentile(draws, [tail, 100.0 - tail], axis=0)
    return {k: {"ratio": float(r0[i]), "lo": float(lo[i]), "hi": float(hi[i])}
            for i, k in enumerate(("p50", "p99"))}
