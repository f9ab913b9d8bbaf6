"""Read finished runs: a training run's report.json and a label run's label_eval.json.

AP values are fractions in [0, 1] as mapping.eval.chamfer_ap writes them (ChamferApResult.to_dict:
per class the mean over the 0.5 / 1.0 / 1.5 m thresholds, then the mean over classes).
Training runs are scored on the validation split against the full GT (mode "full"; "observed"
when the label store covers the validation keyframes). Label runs carry AP per split and
over all their keyframes ("all"), and the coverage of every keyframe.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from mapping.data.io import DataError
from mapping.eval.lengths import LengthStats
from mapping.report.summaries import read_result
from mapping.train.run_report import RunReport

CLASSES = ("ped_crossing", "divider", "boundary")  # the paper's column order: ped., div., bdry.


@dataclass(frozen=True)
class ApScores:
    """One evaluation: AP per class (mean over thresholds) and mAP, in [0, 1]."""

    per_class: dict[str, float]
    mean: float
    num_samples: int

    @staticmethod
    def from_dict(d: Mapping, where: str) -> "ApScores":
        try:
            per_class = {name: float(v["mean"]) for name, v in d["AP"].items()}
            return ApScores(per_class, float(d["mAP"]), int(d.get("num_samples", 0)))
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(f"{where}: not a Chamfer AP result ({e!r})") from e


@dataclass(frozen=True)
class TrainResult:
    """The last validation of a finished training run."""

    folder: Path
    full: ApScores
    observed: ApScores | None
    train_samples: int
    val_samples: int
    epochs: int
    steps: int
    seconds: float
    config: dict
    step_seconds: float = float("nan")  # median optimiser step (the trainer's step_seconds_median)
    lengths: LengthStats | None = None  # per-class length diagnostics of the last validation
    seed: int | None = None  # the run's seed (config), None when the config does not say
    device: str = ""  # the trainer's device ("cuda:0", "cpu")


@dataclass(frozen=True)
class LabelResult:
    """A finished label run: AP of the labels against the GT and the coverage of every keyframe."""

    folder: Path
    store: str
    full: dict[str, ApScores]  # split | "all" -> AP over the full BEV range
    observed: dict[str, ApScores]  # ... over the observed area only
    coverage: dict[str, float]  # keyframe token -> coverage m in [0, 1]
    split_of: dict[str, str]  # keyframe token -> split
    total_s: float  # label generation time summed over the groups (as recorded when they ran)

    def coverages(self, split: str | None) -> list[float]:
        return [c for t, c in self.coverage.items() if split in (None, "all", self.split_of.get(t))]

    def pick(self, split: str) -> str:
        """`split` when the run scored it, else "all"."""
        return split if split in self.full else "all"


def _scores(result) -> ApScores:
    return ApScores(dict(zip(result.class_names, map(float, result.class_ap))), float(result.mean_ap),
                    int(result.num_samples))  # fmt: skip


def read_train_result(folder: str | Path) -> TrainResult:
    path = Path(folder) / "report.json"
    d = read_result(folder, "report.json")
    if isinstance(d, dict) and not d.get("evals"):
        raise DataError(f"{path}: the run has no validation result (no val split?)")
    rep = RunReport.from_json(d, str(path))
    last = rep.last_eval
    if last is None:
        raise DataError(f"{path}: the run has no validation result (no val split?)")
    full, observed = last.result("full"), last.result("observed")
    if full is None:
        raise DataError(f"{path}: the last validation has no full-range result")
    seed = rep.config.get("seed")
    return TrainResult(
        Path(folder), _scores(full), _scores(observed) if observed is not None else None, rep.train_samples,
        rep.val_samples, rep.epochs, rep.steps, rep.seconds, rep.config, rep.step_seconds_median, last.lengths,
        int(seed) if isinstance(seed, int) else None, rep.device,
    )  # fmt: skip


def read_label_eval(folder: str | Path) -> LabelResult:
    """The label_eval.json scripts/make_pseudolabels.py writes into its run directory (fields: that script)."""
    path = Path(folder) / "label_eval.json"
    d = read_result(folder, "label_eval.json")
    if d.get("version") != 1:
        raise DataError(f"{path}: unsupported label_eval version {d.get('version')!r}")
    try:
        full = {s: ApScores.from_dict(v["full"], f"{path}: ap.{s}.full") for s, v in d["ap"].items()}
        observed = {s: ApScores.from_dict(v["observed"], f"{path}: ap.{s}.observed") for s, v in d["ap"].items()}
        keyframes = d["keyframes"]
        coverage = {t: float(k["coverage"]) for t, k in keyframes.items()}
        split_of = {t: str(k.get("split")) for t, k in keyframes.items()}
        total = float(d.get("timings", {}).get("total_s", 0.0))
        return LabelResult(Path(folder), str(d["store"]), full, observed, coverage, split_of, total)
    except (KeyError, TypeError, AttributeError) as e:
        raise DataError(f"{path}: missing or malformed field ({e!r})") from e
