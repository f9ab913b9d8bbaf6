"""The claims table: each of the paper's claims as a paired difference across seeds, with a verdict.

The rule (mapping.report.stats): holds when the one-sided 95 % lower bound of the mean paired
difference is above 0, fails when the upper bound is below 0, inconclusive otherwise (and below
two seeds). Label-run claims compare deterministic numbers (n = 1).
"""

from __future__ import annotations

from collections.abc import Sequence

from mapping.report.config import Claim
from mapping.report.stats import Paired, paired, t_quantile
from mapping.report.tables import DASH, Runs


def _value(scores, cls: str) -> float | None:
    if scores is None:
        return None
    return scores.mean if cls == "mean" else scores.per_class.get(cls)


def claim_values(claim: Claim, run_id: str, runs: Runs, label_split: str, coverage_split: str) -> dict:
    """{seed: value in [0, 1]} of one side of a claim (a label run: {None: value})."""
    lab = runs.labels(run_id)
    if lab is not None:
        if claim.cls == "coverage":
            vals = lab.coverages(lab.pick(coverage_split))
            return {None: sum(vals) / len(vals)} if vals else {}
        area = lab.full if claim.metric == "full" else lab.observed
        v = _value(area.get(lab.pick(label_split)), claim.cls)
        return {} if v is None else {None: v}
    out = {}
    for r in runs.trains(run_id):
        v = _value(r.full if claim.metric == "full" else r.observed, claim.cls)
        if v is not None:
            out[r.seed] = v
    return out


def evaluate_claim(claim: Claim, runs: Runs, label_split: str, coverage_split: str) -> Paired:
    a = claim_values(claim, claim.run, runs, label_split, coverage_split)
    if claim.baseline is None:
        return paired(a, float(claim.threshold))
    return paired(a, claim_values(claim, claim.baseline, runs, label_split, coverage_split))


def _pct(x: float) -> str:
    return f"{100 * x:+.1f}"


def tab_claims(claims: Sequence[Claim], runs: Runs, label_split: str = "val", coverage_split: str = "train") -> str:
    lines = ["| Claim | paper | this benchmark: difference | per seed | one-sided 95 % bound | verdict |",
             "|---|---|---:|---|---:|---|"]  # fmt: skip
    for c in claims:
        d = evaluate_claim(c, runs, label_split, coverage_split)
        if d.n == 0:
            lines.append(f"| {c.label} | {c.paper or DASH} | {DASH} | {DASH} | {DASH} | missing |")
            continue
        diff = _pct(d.mean) + (f" ± {100 * d.std:.1f} (n = {d.n})" if d.n > 1 else " (n = 1)")
        seeds = ", ".join(f"{_pct(x)}" if s is None else f"s{s}: {_pct(x)}" for s, x in zip(d.seeds, d.differences))
        bound = f"{_pct(d.mean - d.bound)} (t = {t_quantile(d.n):.2f})" if d.n > 1 else DASH
        lines.append(f"| {c.label} | {c.paper or DASH} | {diff} | {seeds} | {bound} | **{d.verdict()}** |")
    return "\n".join(lines)
