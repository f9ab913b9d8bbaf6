"""What a training run reports: per-epoch losses, validations (AP + length diagnostics), the run report.

Frozen records with to_json / from_json. RunReport.to_json is report.json's content (the format
mapping.report.collect reads and docs/results commits); from_json raises DataError naming the file
and the field. Losses are the weighted terms the criterion reports, keyed by name (mapping.train.losses).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from mapping.data.io import DataError
from mapping.eval.chamfer_ap import ChamferApResult
from mapping.eval.lengths import LengthStats


@dataclass(frozen=True)
class EpochRecord:
    """One finished epoch: optimiser steps so far and the epoch's mean of every weighted loss term."""

    epoch: int
    step: int
    losses: dict[str, float]  # term name ("loss", "cls", "d0.cls", "bev_seg", ...) -> mean

    def to_json(self) -> dict:
        return {"epoch": self.epoch, "step": self.step, "losses": dict(self.losses)}

    @staticmethod
    def from_json(d: dict, where: str = "history") -> "EpochRecord":
        try:
            return EpochRecord(int(d["epoch"]), int(d["step"]), {str(k): float(v) for k, v in d["losses"].items()})
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise DataError(f"{where}: not an epoch record (missing or malformed field {e!r})") from e


@dataclass(frozen=True)
class EvalEntry:
    """One validation: Chamfer AP per mode (full range first, then observed area) and the length diagnostics."""

    epoch: int
    step: int
    results: tuple[ChamferApResult, ...]
    markdown: str
    lengths: Optional[LengthStats] = None  # mapping.eval.lengths (absent in reports written before it)

    def result(self, mode: str = "full") -> Optional[ChamferApResult]:
        return next((r for r in self.results if r.mode == mode), None)

    def to_json(self) -> dict:
        out = {"epoch": self.epoch, "step": self.step, "results": [r.to_dict() for r in self.results],
               "markdown": self.markdown}
        if self.lengths is not None:
            out["lengths"] = self.lengths.to_json()
        return out

    @staticmethod
    def from_json(d: dict, where: str = "evals") -> "EvalEntry":
        try:
            results = tuple(ChamferApResult.from_dict(r, f"{where}.results[{i}]") for i, r in enumerate(d["results"]))
            lengths = LengthStats.from_json(d["lengths"], f"{where}.lengths") if d.get("lengths") else None
            return EvalEntry(int(d["epoch"]), int(d["step"]), results, str(d.get("markdown", "")), lengths)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise DataError(f"{where}: not an evaluation entry ({e})") from e


_REPORT_FIELDS = ("name", "device", "world_size", "epochs", "steps", "train_samples", "val_samples", "seconds",
                  "step_seconds_median", "data_seconds_median")


@dataclass(frozen=True)
class RunReport:
    """What a finished run leaves (report.json): counts, timings, per-epoch losses, every validation, config."""

    name: str
    device: str
    world_size: int
    epochs: int  # completed
    steps: int
    train_samples: int
    val_samples: int
    seconds: float  # wall clock of this process's fit() (a resumed run counts its part)
    step_seconds_median: float  # one optimiser step incl. assignment, without data loading
    data_seconds_median: float  # waiting for the next batch
    losses: dict[str, float]  # last epoch's mean of each term
    history: tuple[EpochRecord, ...]
    evals: tuple[EvalEntry, ...]
    config: dict = field(default_factory=dict)  # the resolved run config as composed (nested plain values)

    @property
    def last_eval(self) -> Optional[EvalEntry]:
        return self.evals[-1] if self.evals else None

    def to_json(self) -> dict:
        out = {k: getattr(self, k) for k in _REPORT_FIELDS}
        return {**out, "losses": dict(self.losses), "history": [h.to_json() for h in self.history],
                "evals": [e.to_json() for e in self.evals], "config": self.config}

    @staticmethod
    def from_json(d: dict, where: str = "report.json") -> "RunReport":
        """A report.json's content; fields that older reports lack (name, device, timings, history) get defaults."""
        if not isinstance(d, dict):
            raise DataError(f"{where}: a run report must be a JSON object, got {type(d).__name__}")
        optional = {"name": "", "device": "", "world_size": 1, "step_seconds_median": float("nan"),
                    "data_seconds_median": float("nan")}
        kinds = dict(zip(_REPORT_FIELDS, (str, str, int, int, int, int, int, float, float, float)))
        try:
            head = {k: kinds[k](d[k] if k in d or k not in optional else optional[k]) for k in _REPORT_FIELDS}
            losses = {str(k): float(v) for k, v in (d.get("losses") or {}).items()}
            history = tuple(EpochRecord.from_json(h, f"{where}: history[{i}]")
                            for i, h in enumerate(d.get("history") or []))  # fmt: skip
            evals = tuple(EvalEntry.from_json(e, f"{where}: evals[{i}]") for i, e in enumerate(d["evals"]))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise DataError(f"{where}: missing or malformed field {e!r}") from e
        return RunReport(**head, losses=losses, history=history, evals=evals, config=d.get("config") or {})

    def markdown(self) -> str:
        lines = [
            f"# Training run `{self.name}`",
            "",
            f"- device: {self.device} x {self.world_size} process(es)",
            f"- epochs {self.epochs}, optimiser steps {self.steps}, train samples {self.train_samples}, "
            f"val samples {self.val_samples}",
            f"- wall clock {self.seconds:.1f} s; median step {self.step_seconds_median * 1e3:.0f} ms "
            f"(+ {self.data_seconds_median * 1e3:.0f} ms data)",
            "- last epoch losses: " + ", ".join(f"{k} {v:.4f}" for k, v in sorted(self.losses.items()) if "." not in k),
            "",
        ]
        if self.evals:
            last = self.evals[-1]
            lines += [f"## Validation AP (epoch {last.epoch}, step {last.step})", "", last.markdown]
        return "\n".join(lines) + "\n"
