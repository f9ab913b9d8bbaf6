"""Spread over seeds and the verdict rule of the claims table.

A row of a table trained with several seeds shows mean +- sample standard deviation (n - 1 in
the denominator) over its seeds. A claim "A beats B" is tested on the paired differences
d_s = A_s - B_s over the seeds s that both rows finished (the same seed means the same
initialisation and data order), or d_s = A_s - threshold for a level:

    holds         n >= 2 and mean(d) - t * se > 0    (the one-sided 95 % lower bound above 0)
    fails         n >= 2 and mean(d) + t * se < 0    (the claim's opposite, bounded the same way)
    inconclusive  otherwise, or n < 2

with se = std(d) / sqrt(n) and t the one-sided 95 % quantile of Student's t with n - 1 degrees of
freedom (2.92 for 3 seeds, 6.31 for 2): a paired one-sided t-test at the 5 % level each way. A
deterministic comparison (label runs: one number each) has n = 1 and is reported as measured,
with the verdict "holds" / "fails" by its sign only ("n = 1, no spread").
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from scipy import stats as _scipy_stats

CONFIDENCE = 0.95


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, sample std (0 for one value), n); NaNs for no value."""
    v = [float(x) for x in values]
    n = len(v)
    if n == 0:
        return float("nan"), float("nan"), 0
    m = sum(v) / n
    s = math.sqrt(sum((x - m) ** 2 for x in v) / (n - 1)) if n > 1 else 0.0
    return m, s, n


def t_quantile(n: int, confidence: float = CONFIDENCE) -> float:
    """One-sided Student-t quantile with n - 1 degrees of freedom (inf for n < 2)."""
    return float(_scipy_stats.t.ppf(confidence, n - 1)) if n >= 2 else float("inf")


@dataclass(frozen=True)
class Paired:
    """Paired differences of a claim over the seeds both sides have."""

    seeds: tuple[int | None, ...]
    differences: tuple[float, ...]  # claimed direction: > 0 supports the claim

    @property
    def n(self) -> int:
        return len(self.differences)

    @property
    def mean(self) -> float:
        return mean_std(self.differences)[0]

    @property
    def std(self) -> float:
        return mean_std(self.differences)[1]

    @property
    def bound(self) -> float:
        """Half-width of the one-sided 95 % interval: t * std / sqrt(n) (inf below 2 seeds)."""
        return t_quantile(self.n) * self.std / math.sqrt(self.n) if self.n >= 2 else float("inf")

    def verdict(self) -> str:
        if self.n == 0:
            return "missing"
        if self.n == 1:
            return "holds (n = 1)" if self.mean > 0 else "fails (n = 1)"
        if self.mean - self.bound > 0:
            return "holds"
        if self.mean + self.bound < 0:
            return "fails"
        return "inconclusive"


def paired(a: Mapping[int | None, float], b: Mapping[int | None, float] | float) -> Paired:
    """Differences a_s - b_s over the common seeds (b a number: a_s - b for every seed of a)."""
    if isinstance(b, Mapping):
        seeds = tuple(s for s in sorted(a, key=lambda s: (s is None, s)) if s in b)
        return Paired(seeds, tuple(a[s] - b[s] for s in seeds))
    seeds = tuple(sorted(a, key=lambda s: (s is None, s)))
    return Paired(seeds, tuple(a[s] - float(b) for s in seeds))
