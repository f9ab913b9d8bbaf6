"""Every option of every config group composes against its typed schema; misspelt keys fail."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ConfigKeyError

from mapping.configs import GROUP_SCHEMAS, _schema, register_configs, to_dataclass

CONF = Path(__file__).resolve().parents[1] / "conf"
register_configs()

OPTIONS = sorted(
    (group, p.stem) for group in GROUP_SCHEMAS if (CONF / group).is_dir() for p in (CONF / group).glob("*.yaml")
)


def test_every_group_has_options():
    groups = {g for g, _ in OPTIONS}
    assert groups == {g for g in GROUP_SCHEMAS if (CONF / g).is_dir()}
    assert {"world", "model", "post", "assign", "segmenter"} <= groups


def _compose(*overrides: str):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=list(overrides))


DEFAULT_GROUPS = set(_compose().keys())


def _select(group: str, option: str) -> str:
    return f"{group}={option}" if group in DEFAULT_GROUPS else f"+{group}={option}"


# options that need a user's value (a path, a model id) get one; without it they must fail naming the field
REQUIRED = {
    ("segmenter", "label_dir"): ("segmenter.label_dir", "/labels"),
    ("segmenter", "mask2former"): ("segmenter.model", "org/mask2former-vistas-v2"),
    ("maptr", "default"): ("+nuscenes", "default"),
}


@pytest.mark.parametrize("group,option", OPTIONS)
def test_option_composes_to_schema(group, option):
    extra = REQUIRED.get((group, option))
    if extra is not None and not extra[0].startswith("+"):
        with pytest.raises(ValueError, match=extra[0]):
            to_dataclass(_compose(_select(group, option))[group], _schema(GROUP_SCHEMAS[group]))
    cfg = _compose(_select(group, option), *([f"{extra[0]}={extra[1]}"] if extra else []))
    obj = to_dataclass(cfg[group], _schema(GROUP_SCHEMAS[group]))
    assert type(obj).__name__ == GROUP_SCHEMAS[group].split(":")[1]


@pytest.mark.parametrize("group", sorted({g for g, _ in OPTIONS}))
def test_misspelt_key_fails_at_compose(group):
    option = next(o for g, o in OPTIONS if g == group)
    with pytest.raises((ConfigCompositionException, ConfigKeyError)):
        _compose(_select(group, option), f"{group}.no_such_key_xyz=1")


def test_experiments_compose():
    for exp in sorted(p.stem for p in (CONF / "exp").glob("*.yaml")):
        cfg = _compose(f"+exp={exp}")
        assert cfg is not None


@pytest.mark.parametrize("group", sorted(GROUP_SCHEMAS))
def test_schema_named_by_its_own_module(group):
    # GROUP_SCHEMAS is the one registry: each entry names the module that defines the schema
    module, name = GROUP_SCHEMAS[group].split(":")
    assert _schema(GROUP_SCHEMAS[group]).__module__ == module, (group, name)


def _leaves(node: dict, prefix: str = ""):
    for k, v in node.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


@pytest.mark.parametrize("group,option", OPTIONS)
def test_option_states_only_what_differs_from_its_schema(group, option):
    # an option built on its schema alone (defaults: [<group>_schema, _self_]) restates no schema default
    import yaml
    from omegaconf import OmegaConf

    from mapping.configs import structured

    text = yaml.safe_load((CONF / group / f"{option}.yaml").read_text()) or {}
    if [d for d in text.pop("defaults", []) if d != "_self_"] != [f"{group}_schema"]:
        return  # built on another option: restating a schema value may override that option
    schema = dict(_leaves(OmegaConf.to_container(structured(_schema(GROUP_SCHEMAS[group])))))
    restated = [k for k, v in _leaves(text) if k in schema and schema[k] == v]
    assert not restated, f"conf/{group}/{option}.yaml restates the schema's defaults: {restated}"
