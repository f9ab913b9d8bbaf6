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
from omegaconf import DictConfig, OmegaConf

T = TypeVar("T")

# group name -> "module:ClassName" of its schema
GROUP_SCHEMAS: dict[str, str] = {}


def register_group(group: str, target: str) -> None:
    GROUP_SCHEMAS[group] = target


def _schema(target: str) -> type:
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


def register_configs() -> None:
    """Store every group's schema as '<group>/<group>_schema'."""
    cs = ConfigStore.instance()
    for group, target in GROUP_SCHEMAS.items():
        cs.store(group=group, name=f"{group}_schema", node=_schema(target))


def to_dataclass(node: DictConfig | dict[str, Any], cls: type[T]) -> T:
    """A composed config node as a frozen schema instance (validated by OmegaConf against cls)."""
    merged = OmegaConf.merge(OmegaConf.structured(cls), node)
    obj = OmegaConf.to_object(merged)
    assert dataclasses.is_dataclass(obj), obj
    return obj  # type: ignore[return-value]
