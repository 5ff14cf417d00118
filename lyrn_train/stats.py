"""Interval and paired-test arithmetic for closed-loop success rates.

``wilson_interval(k, n)``: the Wilson score interval of a binomial proportion (percent), the interval every
GSS table prints. ``mcnemar(a, b)``: the exact McNemar test of two settings run on the same trajectories
(a two-sided binomial test on the discordant pairs), the test behind every paired comparison.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of ``k`` successes in ``n`` trials, in percent; (0, 100) when n = 0."""
    if n <= 0:
        return (0.0, 100.0)
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    d = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (100.0 * max(0.0, centre - half), 100.0 * min(1.0, centre + half))


@dataclass(frozen=True)
class PairedComparison:
    """Two settings on the same ``n`` trajectories: successes of each, the discordant pairs (only A
    succeeded: ``a_only``; only B: ``b_only``), the difference B - A in points and McNemar's exact p."""

    n: int
    a_successes: int
    b_successes: int
    a_only: int
    b_only: int
    difference_points: float
    p_value: float

    def line(self, a: str = "A", b: str = "B") -> str:
        return (f"{b} - {a}: {self.difference_points:+.1f} points on {self.n} paired trajectories "
                f"({self.b_only} gained, {self.a_only} lost; McNemar exact p = {self.p_value:.3g})")


def _binom_two_sided(k: int, n: int) -> float:
    """Exact two-sided binomial test p-value at p = 0.5 (the sum of outcomes no likelier than k)."""
    if n == 0:
        return 1.0
    probs = [math.comb(n, i) * 0.5**n for i in range(n + 1)]
    pk = probs[k]
    return min(1.0, sum(q for q in probs if q <= pk * (1 + 1e-7)))


def mcnemar(a: list[bool], b: list[bool]) -> PairedComparison:
    """Paired comparison of per-trajectory successes ``a`` and ``b`` (same trajectories, same order)."""
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need the same trajectories, got {len(a)} and {len(b)}")
    a_only = sum(x and not y for x, y in zip(a, b, strict=True))
    b_only = sum(y and not x for x, y in zip(a, b, strict=True))
    n = len(a)
    diff = 100.0 * (sum(b) - sum(a)) / n if n else 0.0
    return PairedComparison(n, int(sum(a)), int(sum(b)), a_only, b_only, diff,
                            _binom_two_sided(min(a_only, b_only), a_only + b_only))
