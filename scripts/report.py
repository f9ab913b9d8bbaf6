"""Reproduce the paper's tables and figures on the synthetic benchmark (Hydra entry point).

    python scripts/report.py                               # report=cpu_smoke: every code path, tiny world, minutes
    python scripts/report.py report=gpu                    # the full set of runs on one GPU (a few hours)
    python scripts/report.py report=gpu report.run_missing=false   # only collect what is finished
    python scripts/report.py report=gpu report.out_dir=/tmp/results
    python scripts/report.py report=bench_gpu              # the bench world's report from its committed summaries

Runs what is missing (worker processes calling the library entry points that scripts/train.py and
scripts/make_pseudolabels.py call, with explicit overrides, in <report.runs_dir>/<preset>/<run>-<hash>/:
label runs one at a time and first, then up to report.parallel training runs side by side, within
report.deadline_s), collects the
finished ones and writes Tab. 1, 2, 3, S1 and Fig. 5, 7 as markdown + PNG into report.out_dir
(default docs/results/<preset>/). A rerun reuses every finished run; an interrupted run resumes
(training from its last checkpoint, labels from their cached stages). Presets: conf/report/.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from mapping.configs import to_dataclass
from mapping.report.config import ReportConfig, register_report_app

REPO = Path(__file__).resolve().parents[1]

register_report_app()


@hydra.main(config_path="../conf", config_name="report_app", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from mapping.report.build import build_report  # noqa: PLC0415

    cfg.data_root = str(Path(cfg.data_root).absolute())  # the runs start in the repository root
    OmegaConf.resolve(cfg)
    report = to_dataclass(cfg.report, ReportConfig)
    out_dir = Path(report.out_dir) if report.out_dir else REPO / "docs" / "results" / report.name
    build_report(report, Path(report.runs_dir).absolute(), out_dir.absolute())


if __name__ == "__main__":
    main()
