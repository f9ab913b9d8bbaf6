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
    """What the tables read: per run id its summary inside the report (relative path), status and result."""

    def __init__(self, summaries: Mapping[str, Path], status: Mapping[str, str], results: Mapping[str, object]):
        self.summaries, self.status, self.results = summaries, status, results

    def ref(self, run_id: str) -> str:
        """The link to the run's summary, or its status when it has no result."""
        if run_id not in self.results:
            return f"{run_id}: {self.status.get(run_id, 'not planned')}"
        return link(self.summaries[run_id], run_id) if run_id in self.summaries else f"`{run_id}`"

    def train(self, run_id: str) -> TrainResult | None:
        r = self.results.get(run_id)
        return r if isinstance(r, TrainResult) else None

    def labels(self, run_id: str) -> LabelResult | None:
        r = self.results.get(run_id)
        return r if isinstance(r, LabelResult) else None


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
    """Online model AP on the validation split, full GT (paper Tab. 2 / Tab. 3)."""
    lines = [f"| {head} | {AP_HEAD} | train samples | steps | minutes | run |", "|---|" + "---:|" * 7 + "---|"]
    for row in rows:
        r = runs.train(row.run)
        extra = f"{r.train_samples} | {r.steps} | {r.seconds / 60:.1f}" if r else " | ".join([DASH] * 3)
        lines.append(f"| {row.label} | {ap_cells(r.full if r else None)} | {extra} | {runs.ref(row.run)} |")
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


def tab_curve(
    points: Sequence[tuple[float, str, str]], pretrain: str, runs: Runs, controls: Sequence[str] | None = None
) -> str:
    """Fig. 7's numbers: per GT fraction the GT-only and semi-supervised mAP (validation, full GT);
    with controls (one run id per point) also the equal-total-steps GT-only mAP and the gain over it."""
    extra_head, extra_rule = (" GT only, equal total steps | gain over it |", "---:|---:|") if controls else ("", "")
    lines = [f"| GT fraction | train samples | GT only | semi-supervised | gain |{extra_head} runs |",
             f"|---:|---:|---:|---:|---:|{extra_rule}---|"]  # fmt: skip
    for k, (f, semi_id, gt_id) in enumerate(points):
        semi, gt = runs.train(semi_id), runs.train(gt_id)
        n = (semi or gt).train_samples if (semi or gt) else None
        gain = f"{100 * (semi.full.mean - gt.full.mean):+.1f}" if semi and gt else DASH
        extra, refs = "", f"{runs.ref(gt_id)}, {runs.ref(semi_id)}"
        if controls:
            ctl = runs.train(controls[k])
            over = f"{100 * (semi.full.mean - ctl.full.mean):+.1f}" if semi and ctl else DASH
            extra, refs = f" {pct(ctl.full.mean if ctl else None)} | {over} |", f"{refs}, {runs.ref(controls[k])}"
        lines.append(f"| {100 * f:g} % | {n if n is not None else DASH} | {pct(gt.full.mean if gt else None)} | "
                     f"{pct(semi.full.mean if semi else None)} | {gain} |{extra} {refs} |")  # fmt: skip
    pre = runs.train(pretrain)
    blanks = f" {DASH} | {DASH} |" if controls else ""
    lines.append(f"| 0 % (pre-training only) | {DASH} | {DASH} | {pct(pre.full.mean if pre else None)} | {DASH} |"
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
