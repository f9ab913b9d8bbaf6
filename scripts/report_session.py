"""A report spread over GPU jobs: prepare a machine, restore what earlier jobs left, pack what the next needs.

    python scripts/report_session.py prepare report=bench_gpu            # simulate the world, segment every trip
    python scripts/report_session.py unpack --archives .bench report=bench_gpu   # label stores, checkpoints back
    python scripts/report_session.py pack --out $OUT report=bench_gpu    # archives + results.tgz into $OUT
    python scripts/report_session.py status report=bench_gpu             # finished / missing runs

Overrides after the action compose the report app (scripts/report.py's: report=<preset>, data_root,
report.*). `prepare` builds what every run of the preset shares, with all cores: the world (simulated
on the preset's device) and the segmentation cache of every trip (mapping.labels.segment_cache.
segment_trips; the synthetic segmenter is a CPU step of ~0.1 s an image), the latter only when the
first unfinished run needs labels (--segment auto: a fresh machine's first job trains the GT rows).
`pack` writes the label stores and the checkpoints unfinished runs need (mapping.report.transfer),
plus results.tgz: the report's folder (README, figures, runs.json) and the committed run summaries,
to be unpacked into the repository and committed (the job's logs land in .bench_logs/, ignored).
scripts/gpu_session.sh's `report` phase runs prepare, unpack, the report within its deadline and pack.
"""

from __future__ import annotations

import argparse
import os
import sys
import tarfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MAX_FILES = 8  # files a GPU job may return
LOGS_DIR = ".bench_logs"  # results.tgz's logs, unpacked in the repository root: ignored by git, not carried


def load(overrides: list[str]):
    """(ReportConfig, absolute data root) of the report app composed with `overrides`."""
    from hydra import compose, initialize_config_dir  # noqa: PLC0415
    from omegaconf import OmegaConf  # noqa: PLC0415

    from mapping.configs import to_dataclass  # noqa: PLC0415
    from mapping.report.config import ReportConfig, register_report_app  # noqa: PLC0415

    register_report_app()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("report_app", overrides=overrides)
    cfg.data_root = str(Path(cfg.data_root).absolute())
    OmegaConf.resolve(cfg)
    return to_dataclass(cfg.report, ReportConfig), Path(cfg.data_root)


def first_needs_labels(report) -> bool:
    """Whether the plan's first unfinished run needs labels (mapping.report.runs.first_unfinished_needs_labels)."""
    from mapping.report.runs import first_unfinished_needs_labels, plan  # noqa: PLC0415

    return first_unfinished_needs_labels(plan(report, Path(report.runs_dir).absolute(), REPO))


def prepare(report, processes: int, segment: str = "auto") -> None:
    """The world, and (segment: always, or auto when the first unfinished run needs labels) the segmentation
    cache. Skipped segmentations are not lost work: a label or training run segments the trips it reads."""
    from mapping.data.source import open_source  # noqa: PLC0415 (heavy: warp, simulator)
    from mapping.labels.segment_cache import segment_trips  # noqa: PLC0415
    from mapping.run_config import compose_run  # noqa: PLC0415

    run = compose_run([*report.common, *report.labels_common, *report.label_variant])  # what the label runs see
    t0 = time.perf_counter()
    store = open_source(run.source, run.data_root, world=run.world, nuscenes=run.nuscenes, device=run.device)
    t1 = time.perf_counter()
    trips = store.trips()
    if segment == "always" or (segment == "auto" and first_needs_labels(report)):
        segment_trips(store, trips, run.segmenter, run.recon, run.data_root, processes)
        done = f"segmentations in {time.perf_counter() - t1:.0f} s ({processes} processes)"
    else:
        done = "segmentations left for later (" + ("--segment never" if segment == "never" else
                                                  "the next runs need no labels") + ")"  # fmt: skip
    print(f"[prepare] world {store.root} ({len(trips)} trips) in {t1 - t0:.0f} s; {done}")


def _arcname(folder: Path) -> str:
    """A folder's name in results.tgz: its path in the repository (unpacked in the repository root), else its name."""
    try:
        return folder.absolute().relative_to(REPO).as_posix()
    except ValueError:
        return folder.name


def _tail(path: Path, lines: int = 200) -> bytes:
    return b"\n".join(path.read_bytes().splitlines()[-lines:]) + b"\n"


def pack(report, data_root: Path, out: Path, results: bool, logs: Path | None = None) -> None:
    import io  # noqa: PLC0415

    from mapping.report.runs import plan  # noqa: PLC0415
    from mapping.report.transfer import pack as pack_archives  # noqa: PLC0415

    planned = plan(report, Path(report.runs_dir).absolute(), REPO)
    packed = pack_archives(data_root, planned, out)
    files = [(p.path, p.bytes, ", ".join(p.members[:3]) + (" ..." if len(p.members) > 3 else "")) for p in packed]
    if results:
        path = out / "results.tgz"
        report_dir = Path(report.out_dir) if report.out_dir else REPO / "docs" / "results" / report.name
        folders = [report_dir] + ([REPO / report.summaries_dir] if report.summaries_dir else [])
        with tarfile.open(path, "w:gz") as tar:
            for folder in dict.fromkeys(folders):
                if folder.is_dir():
                    tar.add(folder, arcname=_arcname(folder))
            if logs is not None and logs.is_dir():
                tar.add(logs, arcname=LOGS_DIR)
            for run_id, run in planned.items():  # why a run is not finished: the end of its log
                if not run.finished and (run.folder / "run.log").is_file():
                    info = tarfile.TarInfo(f"{LOGS_DIR}/runs/{run_id}.log")
                    data = _tail(run.folder / "run.log")
                    info.size = len(data)
                    tar.addfile(info, io.BytesIO(data))
        files.append((path, path.stat().st_size, "report folder + summaries + logs (unpack in the repository root)"))
    print("| file | MiB | holds |\n|---|---:|---|")
    for path, size, what in files:
        print(f"| {path.name} | {size / 2**20:.2f} | {what} |")
    if len(files) > MAX_FILES:
        sys.exit(f"[pack] {len(files)} files: a GPU job returns at most {MAX_FILES}")


def status(report, claims: bool) -> None:
    from mapping.report.runs import plan  # noqa: PLC0415

    planned = plan(report, Path(report.runs_dir).absolute(), REPO)
    missing = [i for i, r in planned.items() if not r.finished]
    print(f"[status] {report.name}: {len(planned) - len(missing)} of {len(planned)} runs finished "
          f"({sum(r.local for r in planned.values())} on this machine); missing: "
          + (", ".join(missing[:12]) + (f" ... (+{len(missing) - 12})" if len(missing) > 12 else "") if missing else "none"))
    readme = (Path(report.out_dir) if report.out_dir else REPO / "docs" / "results" / report.name) / "README.md"
    if claims and readme.is_file():
        text = readme.read_text()
        if "## Claims" in text:
            section = text.split("## Claims", 1)[1].split("\n## ", 1)[0]
            print("## Claims" + section)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("action", choices=("prepare", "unpack", "pack", "status"))
    parser.add_argument("--archives", type=Path, default=REPO / ".bench", help="unpack: folder of earlier archives")
    parser.add_argument("--out", type=Path, default=Path(os.environ.get("OUT", "gpu_out")), help="pack: output folder")
    parser.add_argument("--no-results", action="store_true", help="pack: leave results.tgz out")
    parser.add_argument("--logs", type=Path, help="pack: a folder of phase logs to put into results.tgz")
    parser.add_argument("--claims", action="store_true", help="status: print the report's claims table too")
    parser.add_argument("--segment", choices=("auto", "always", "never"), default="auto",
                        help="prepare: build the segmentation cache (auto: when the first unfinished run needs labels)")
    parser.add_argument("--processes", type=int, default=max(1, (os.cpu_count() or 2) - 2), help="prepare: workers")
    parser.add_argument("overrides", nargs="*", help="report app overrides (report=<preset>, data_root=..., ...)")
    args = parser.parse_intermixed_args(argv)
    report, data_root = load(args.overrides)
    if args.action == "prepare":
        prepare(report, args.processes, args.segment)
    elif args.action == "unpack":
        from mapping.report.transfer import unpack  # noqa: PLC0415

        restored = unpack(args.archives, data_root) if args.archives.is_dir() else []
        print(f"[unpack] {len(restored)} stores / files from {args.archives} into {data_root}")
    elif args.action == "pack":
        pack(report, data_root, args.out, not args.no_results, args.logs)
    else:
        status(report, args.claims)


if __name__ == "__main__":
    main()
