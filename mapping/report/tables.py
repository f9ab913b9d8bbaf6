"""Markdown of the paper's tables from collected runs; every row links to the summary of the run it reads.

AP is printed in percent with one decimal (the paper's format), columns in the paper's
order: ped. (ped_crossing), div. (divider), bdry. (boundary), mean. A row whose run is not
finished says why instead of numbers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from mapping.report.collect import CLASSES, ApScores, LabelResult, TrainResult
from mapping.report.config import Row
from mapping.report.stats import mean_std, paired

AP_HEAD = "ped. | div. | bdry. | mean"
DASH = "–"


def pct(x: float | None) -> str:
    return DASH if x is None else f"{100.0 * x:.1f}"


def ap_cells(s: ApScores | None) -> str:
    if s is None:
        return " | ".join([DASH] * 4)
    return " | ".join([*(pct(s.per_class.get(c)) for c in CLASSES), f"**{pct(s.mean)}**"])


def link(target: Path, text: str) -> str:
    """A markdown link to a file inside the report's folder (target relative to it)."""
    if target.is_absolute() or ".." in target.parts:
        raise ValueError(f"report links stay inside the report's folder, got {target}")
    return f"[{text}]({target.as_posix()})"


class Runs:
    """What the tables read: per run id its summary inside the report (relative path), status and result;
    `members` maps a spec id to its runs (its seeds' runs, or itself)."""

    def __init__(self, summaries: Mapping[str, Path], status: Mapping[str, str], results: Mapping[str, object],
                 members: Mapping[str, Sequence[str]] | None = None):  # fmt: skip
        self.summaries, self.status, self.results = summaries, status, results
        self.members = dict(members or {})

    def ids(self, run_id: str) -> tuple[str, ...]:
        return tuple(self.members.get(run_id, (run_id,)))

    def ref(self, run_id: str) -> str:
        """The link to the run's summary (one per seed), or its status when it has no result."""
        ids = self.ids(run_id)
        if len(ids) > 1:
            return ", ".join(self.ref(i) for i in ids)
        if run_id not in self.results:
            return f"{run_id}: {self.status.get(run_id, 'not planned')}"
        return link(self.summaries[run_id], run_id) if run_id in self.summaries else f"`{run_id}`"

    def train(self, run_id: str) -> TrainResult | None:
        r = self.results.get(run_id)
        return r if isinstance(r, TrainResult) else None

    def trains(self, run_id: str) -> list[TrainResult]:
        """The finished runs of a spec id (one per seed that finished)."""
        return [r for r in (self.train(i) for i in self.ids(run_id)) if r is not None]

    def seeded(self, run_id: str) -> bool:
        return len(self.ids(run_id)) > 1

    def labels(self, run_id: str) -> LabelResult | None:
        r = self.results.get(run_id)
        return r if isinstance(r, LabelResult) else None


def spread(values: Sequence[float], digits: int = 1, scale: float = 100.0) -> str:
    """'m' for one value, 'm ± s' for several (sample std), DASH for none."""
    m, sd, n = mean_std(values)
    if n == 0:
        return DASH
    return f"{scale * m:.{digits}f}" if n == 1 else f"{scale * m:.{digits}f} ± {scale * sd:.{digits}f}"


def ap_spread_cells(scores: Sequence[ApScores]) -> str:
    """Per class and mean: mean ± std over seeds (mean in bold)."""
    if not scores:
        return " | ".join([DASH] * 4)
    cells = [spread([s.per_class[c] for s in scores if c in s.per_class]) for c in CLASSES]
    return " | ".join([*cells, f"**{spread([s.mean for s in scores])}**"])


def tab1(rows: Sequence[Row], runs: Runs, split: str) -> str:
    """Pseudo-label AP against the GT, full BEV range and observed area only (paper Tab. 1)."""
    lines = [f"| Pseudo-labels | Evaluation area | {AP_HEAD} | keyframes | split | run |",
             "|---|---|" + "---:|" * 5 + "---|---|"]
    for row in rows:
        r = runs.labels(row.run)
        s = r.pick(split) if r else split
        for area, scores in (("Full BEV range", r.full.get(s) if r else None),
                             ("Observed area only", r.observed.get(s) if r else None)):  # fmt: skip
            n = str(scores.num_samples) if scores else DASH
            lines.append(f"| {row.label} | {area} | {ap_cells(scores)} | {n} | {s} | {runs.ref(row.run)} |")
    return "\n".join(lines)


def tab_train(rows: Sequence[Row], runs: Runs, head: str = "Training") -> str:
    """Online model AP on the validation split, full GT (paper Tab. 2 / Tab. 3); seeded rows: mean ± std."""
    if any(runs.seeded(row.run) for row in rows):
        return _tab_train_seeds(rows, runs, head)
    lines = [f"| {head} | {AP_HEAD} | train samples | steps | minutes | run |", "|---|" + "---:|" * 7 + "---|"]
    for row in rows:
        r = runs.train(row.run)
        extra = f"{r.train_samples} | {r.steps} | {r.seconds / 60:.1f}" if r else " | ".join([DASH] * 3)
        lines.append(f"| {row.label} | {ap_cells(r.full if r else None)} | {extra} | {runs.ref(row.run)} |")
    return "\n".join(lines)


def _tab_train_seeds(rows: Sequence[Row], runs: Runs, head: str) -> str:
    lines = [f"| {head} | {AP_HEAD} | seeds | observed mAP | train samples | steps | minutes / run | runs |",
             "|---|" + "---:|" * 9 + "---|"]  # fmt: skip
    for row in rows:
        rs = runs.trains(row.run)
        n = f"{len(rs)} of {len(runs.ids(row.run))}"
        observed = spread([r.observed.mean for r in rs if r.observed is not None])
        extra = (f"{rs[0].train_samples} | {rs[0].steps} | {sum(r.seconds for r in rs) / len(rs) / 60:.1f}" if rs
                 else " | ".join([DASH] * 3))  # fmt: skip
        lines.append(f"| {row.label} | {ap_spread_cells([r.full for r in rs])} | {n} | {observed} | {extra} | "
                     f"{runs.ref(row.run)} |")  # fmt: skip
    return "\n".join(lines)


def _length(v: float | None) -> str:
    return DASH if v is None else f"{v:.1f}"


def tab_boundary(rows: Sequence[Row], runs: Runs, cls: str = "boundary") -> str:
    """The boundary study: AP and how much boundary the model draws against the GT and the labels
    (mapping.eval.lengths, last validation, means over seeds of the per-sample means)."""
    lines = [f"| Training configuration | mAP | {cls} AP | {cls} AP observed | predicted m | predicted count | "
             "GT m | GT observed m | label m | predicted / GT | seeds | runs |",
             "|---|" + "---:|" * 10 + "---|"]  # fmt: skip
    for row in rows:
        rs = runs.trains(row.run)
        lens = [r.lengths.of(cls) for r in rs if r.lengths is not None]

        def avg(name: str) -> float | None:
            vals = [getattr(c, name) for c in lens if getattr(c, name) is not None]
            return sum(vals) / len(vals) if vals else None

        ratio = spread([c.predicted_per_gt for c in lens], digits=2, scale=1.0) if lens else DASH
        lines.append(
            f"| {row.label} | {spread([r.full.mean for r in rs])} | {spread([r.full.per_class.get(cls, 0.0) for r in rs])} | "
            f"{spread([r.observed.per_class.get(cls, 0.0) for r in rs if r.observed is not None])} | "
            f"{_length(avg('predicted_m'))} | {_length(avg('predicted_count'))} | {_length(avg('gt_m'))} | "
            f"{_length(avg('gt_observed_m'))} | {_length(avg('label_m'))} | {ratio} | "
            f"{len(rs)} of {len(runs.ids(row.run))} | {runs.ref(row.run)} |"
        )  # fmt: skip
    return "\n".join(lines)


def tab_s1(rows: Sequence[Row], runs: Runs, split: str) -> str:
    """Post-processing sweep: AP on the observed area per class (rows) and variant (columns), paper Tab. S1."""
    heads = [f"{row.group} {row.label}".strip() for row in rows]
    scores = []
    for row in rows:
        r = runs.labels(row.run)
        scores.append(r.observed.get(r.pick(split)) if r else None)
    lines = ["| AP (observed) | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(rows)]
    for name, key in (("ped.", "ped_crossing"), ("div.", "divider"), ("bdry.", "boundary")):
        lines.append(f"| {name} | " + " | ".join(pct(s.per_class.get(key)) if s else DASH for s in scores) + " |")
    lines.append("| **mean** | " + " | ".join(f"**{pct(s.mean)}**" if s else DASH for s in scores) + " |")
    lines.append("| run | " + " | ".join(runs.ref(row.run) for row in rows) + " |")
    return "\n".join(lines)


def coverage_stats(values: Sequence[float]) -> tuple[float, float, float]:
    """Mean coverage and the shares of keyframes with coverage >= 30 % and >= 50 % (the paper's tau_m)."""
    if not values:
        return float("nan"), float("nan"), float("nan")
    n = len(values)
    return sum(values) / n, sum(v >= 0.3 for v in values) / n, sum(v >= 0.5 for v in values) / n


def tab_coverage(rows: Sequence[Row], runs: Runs, split: str) -> str:
    """The numbers behind Fig. 5: mean BEV coverage, the shares above tau_m, label generation time (all groups)."""
    lines = ["| Pseudo-labels | keyframes | mean coverage | >= 30 % | >= 50 % | split | label generation min | run |",
             "|---|---:|---:|---:|---:|---|---:|---|"]  # fmt: skip
    for row in rows:
        r = runs.labels(row.run)
        if r is None:
            lines.append(f"| {row.label} | " + " | ".join([DASH] * 4) + f" | {split} | {DASH} | {runs.ref(row.run)} |")
            continue
        s = r.pick(split)
        vals = r.coverages(s)
        mean, p30, p50 = coverage_stats(vals)
        lines.append(f"| {row.label} | {len(vals)} | {pct(mean)} % | {pct(p30)} % | {pct(p50)} % | {s} | "
                     f"{r.total_s / 60:.1f} | {runs.ref(row.run)} |")  # fmt: skip
    return "\n".join(lines)


def _by_seed(results: Sequence[TrainResult]) -> dict:
    return {r.seed: r.full.mean for r in results}


def gain_text(a: Sequence[TrainResult], b: Sequence[TrainResult]) -> str:
    """Paired difference a - b over common seeds: '+x.x' for one pair, '+x.x ± s.s (n)' for several."""
    d = paired(_by_seed(a), _by_seed(b))
    if d.n == 0:
        return DASH
    return f"{100 * d.mean:+.1f}" if d.n == 1 else f"{100 * d.mean:+.1f} ± {100 * d.std:.1f} ({d.n})"


def tab_curve(
    points: Sequence[tuple[float, str, str]], pretrain: str, runs: Runs, controls: Sequence[str] | None = None
) -> str:
    """Fig. 7's numbers: per GT fraction the GT-only and semi-supervised mAP (validation, full GT);
    with controls (one run id per point) also the equal-total-steps GT-only mAP and the gain over it.
    Seeded points: mean ± std, gains paired by seed."""
    extra_head, extra_rule = (" GT only, equal total steps | gain over it |", "---:|---:|") if controls else ("", "")
    lines = [f"| GT fraction | train samples | GT only | semi-supervised | gain |{extra_head} runs |",
             f"|---:|---:|---:|---:|---:|{extra_rule}---|"]  # fmt: skip
    for k, (f, semi_id, gt_id) in enumerate(points):
        semi, gt = runs.trains(semi_id), runs.trains(gt_id)
        n = (semi or gt)[0].train_samples if (semi or gt) else None
        extra, refs = "", f"{runs.ref(gt_id)}, {runs.ref(semi_id)}"
        if controls:
            ctl = runs.trains(controls[k])
            extra, refs = f" {spread([r.full.mean for r in ctl])} | {gain_text(semi, ctl)} |", f"{refs}, {runs.ref(controls[k])}"
        lines.append(f"| {100 * f:g} % | {n if n is not None else DASH} | {spread([r.full.mean for r in gt])} | "
                     f"{spread([r.full.mean for r in semi])} | {gain_text(semi, gt)} |{extra} {refs} |")  # fmt: skip
    pre = runs.trains(pretrain)
    blanks = f" {DASH} | {DASH} |" if controls else ""
    lines.append(f"| 0 % (pre-training only) | {DASH} | {DASH} | {spread([r.full.mean for r in pre])} | {DASH} |"
                 f"{blanks} {runs.ref(pretrain)} |")  # fmt: skip
    return "\n".join(lines)


def tab_runs(planned: Mapping[str, object], runs: Runs, commands: Mapping[str, str]) -> str:
    """Every run: status, summary and the exact command (the config that produced its numbers)."""
    lines = ["| run | script | status | summary | command |", "|---|---|---|---|---|"]
    for run_id, run in planned.items():
        summary = link(runs.summaries[run_id], runs.summaries[run_id].name) if run_id in runs.summaries else DASH
        cmd = commands[run_id].replace("|", "\\|")
        lines.append(f"| {run_id} | {run.script} | {runs.status.get(run_id, '?')} | {summary} | `{cmd}` |")
    return "\n".join(lines)
