"""Typed Hydra schemas: one dataclass per config group, registered in the ConfigStore.

Each group's schema is the config dataclass of the stage it configures and lives
beside that stage; this module only registers them. A YAML option of group G starts
with ``defaults: [G_schema, _self_]`` so a misspelt key fails at compose time.
Entry scripts turn the composed node into the dataclass with ``to_dataclass``.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, TypeVar

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, ListConfig, OmegaConf

T = TypeVar("T")

# group name -> "module:ClassName" of its schema, the one registry of the groups (the stage modules
# do not register themselves): composing the root config works before any stage module is imported.
GROUP_SCHEMAS: dict[str, str] = {
    "world": "mapping.data.synthetic.config:WorldConfig",
    "segmenter": "mapping.semantics.segmenters:SegmenterConfig",
    "nuscenes": "mapping.data.nuscenes.adapter:NuScenesConfig",
    "source": "mapping.data.source:SourceConfig",
    "maptr": "mapping.labels.export_maptr:MaptrExportConfig",
    "post": "mapping.labels.post:PostConfig",
    "labels": "mapping.labels.pipeline:LabelsConfig",
    "model": "mapping.model.config:ModelConfig",
    "assign": "mapping.train.assign.config:AssignConfig",
    "data": "mapping.train.config:DataConfig",
    "train": "mapping.train.config:TrainConfig",
    "recon": "engine.recon.config:ReconConfig",
    "centerline": "mapping.labels.centerline:CenterlineConfig",
    "semisup": "mapping.train.semisup:SemisupConfig",
    "report": "mapping.report.config:ReportConfig",
}


def _schema(target: str) -> type:
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


def _writable(node: Any) -> Any:
    """Clear the read-only flag OmegaConf puts on nodes of frozen dataclasses, recursively,
    so YAML options and overrides can merge into a frozen schema (to_object still builds
    the frozen dataclasses)."""
    node._set_flag("readonly", None)
    children = node.keys() if isinstance(node, DictConfig) else range(len(node))
    for key in children:
        child = node._get_node(key)
        if isinstance(child, (DictConfig, ListConfig)):
            _writable(child)
    return node


def structured(cls: type) -> DictConfig:
    """OmegaConf.structured(cls), writable even when cls is a frozen dataclass."""
    return _writable(OmegaConf.structured(cls))


def register_configs() -> None:
    """Store every group's schema as '<group>/<group>_schema'."""
    cs = ConfigStore.instance()
    for group, target in GROUP_SCHEMAS.items():
        cs.store(group=group, name=f"{group}_schema", node=structured(_schema(target)))


def to_dataclass(node: DictConfig | dict[str, Any], cls: type[T]) -> T:
    """A composed config node as a frozen schema instance (validated by OmegaConf against cls).

    Interpolations are resolved against the node's own root first (e.g. ${data_root}),
    which a merge into a fresh schema node would no longer see.
    """
    if isinstance(node, DictConfig):
        node = OmegaConf.to_container(node, resolve=True)
    merged = OmegaConf.merge(structured(cls), node)
    obj = OmegaConf.to_object(merged)
    assert dataclasses.is_dataclass(obj), obj
    return obj  # type: ignore[return-value]
