"""One typed run config: the composed root config (conf/config.yaml) converted once, then passed to the stages.

Entry scripts (scripts/train.py, scripts/make_pseudolabels.py) and the report's workers build a
`RunConfig` from the Hydra node they composed (`RunConfig.from_hydra`, or `compose_run` from a list
of overrides) and call the library entry points with it (mapping.train.api.train,
mapping.labels.api.make_labels): the library never sees a DictConfig.

Groups a config composed without them keeps as None (nuscenes, segmenter, recon, post, semisup);
`container` is the whole resolved config as plain values (what a run report records, and what
semi-supervised pre-training compares when it reuses a finished run).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from omegaconf import DictConfig, OmegaConf

from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.data.nuscenes.adapter import NuScenesConfig
from mapping.data.source import SourceConfig
from mapping.data.synthetic.config import WorldConfig
from mapping.labels.pipeline import LabelsConfig
from mapping.labels.post import PostConfig
from mapping.model.config import ModelConfig
from mapping.semantics.segmenters import SegmenterConfig
from mapping.train.assign import AssignConfig
from mapping.train.config import DataConfig, TrainConfig
from mapping.train.semisup import SemisupConfig

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


@dataclass(frozen=True)
class RunConfig:
    """Every stage's typed config of one run (train or label), plus the root keys."""

    data_root: str
    seed: int
    device: str  # auto | cpu | cuda[:N]
    threads: int  # torch intra-op threads on a CPU (threads=N; 1 by default: a shared machine)
    world: WorldConfig
    source: SourceConfig
    labels: LabelsConfig
    model: ModelConfig
    assign: AssignConfig
    data: DataConfig
    train: TrainConfig
    nuscenes: Optional[NuScenesConfig] = None
    segmenter: Optional[SegmenterConfig] = None
    recon: Optional[ReconConfig] = None
    post: Optional[PostConfig] = None
    semisup: Optional[SemisupConfig] = None  # +exp=semisup
    recon_choice: Optional[str] = None  # the `recon` group's option (default / cpu / tiny), for warnings
    container: dict = field(default_factory=dict)  # the resolved config as plain values

    @staticmethod
    def from_hydra(cfg: DictConfig, choices: Mapping[str, str] | None = None) -> "RunConfig":
        """The composed root node (resolved here; interpolations refer to root keys) as a RunConfig."""
        OmegaConf.resolve(cfg)

        def group(name: str, cls: type):
            return to_dataclass(cfg[name], cls) if name in cfg else None

        return RunConfig(
            data_root=str(cfg.data_root), seed=int(cfg.seed), device=str(cfg.device),
            threads=int(cfg.threads), world=to_dataclass(cfg.world, WorldConfig),
            source=group("source", SourceConfig) or SourceConfig(), labels=group("labels", LabelsConfig) or LabelsConfig(),
            model=to_dataclass(cfg.model, ModelConfig), assign=to_dataclass(cfg.assign, AssignConfig),
            data=to_dataclass(cfg.data, DataConfig), train=to_dataclass(cfg.train, TrainConfig),
            nuscenes=group("nuscenes", NuScenesConfig), segmenter=group("segmenter", SegmenterConfig),
            recon=group("recon", ReconConfig), post=group("post", PostConfig), semisup=group("semisup", SemisupConfig),
            recon_choice=(choices or {}).get("recon"), container=OmegaConf.to_container(cfg, resolve=True),
        )  # fmt: skip


def compose_run(overrides: Sequence[str], config_dir: str | Path = CONF_DIR) -> RunConfig:
    """conf/config.yaml composed with `overrides` (no `hydra.*` ones) as a RunConfig.

    Inside a Hydra app (scripts/train.py) the app's own config search path is used; elsewhere
    (the report's workers, tests) `config_dir` is initialised for the call.
    """
    from hydra import compose, initialize_config_dir  # noqa: PLC0415
    from hydra.core.global_hydra import GlobalHydra  # noqa: PLC0415

    bad = [o for o in overrides if o.lstrip("+~").startswith("hydra.") or o.lstrip("+~").startswith("hydra/")]
    if bad:
        raise ValueError(f"compose_run: Hydra's own settings cannot be composed into a run config, got {bad}")
    register_configs()

    def run() -> RunConfig:
        cfg = compose("config", overrides=list(overrides), return_hydra_config=True)
        choices = dict(cfg.hydra.runtime.choices)
        with_hydra = OmegaConf.to_container(cfg, resolve=False)
        del with_hydra["hydra"]
        return RunConfig.from_hydra(OmegaConf.create(with_hydra), choices)

    if GlobalHydra.instance().is_initialized():
        return run()
    with initialize_config_dir(config_dir=str(Path(config_dir).absolute()), version_base="1.3"):
        return run()
