"""The config schema: defaults, and rejection of typos and wrong types naming the key."""

import copy

import pytest
import yaml
from snakemake.utils import validate

from conftest import ROOT, SCHEMA


def _valid(cfg):
    cfg = copy.deepcopy(cfg)
    validate(cfg, str(SCHEMA))
    return cfg


def test_default_config_validates_and_gets_defaults():
    cfg = _valid(yaml.safe_load((ROOT / "config" / "config.yaml").read_text()))
    scene = cfg["scenes"]["square"]
    assert scene["camera_model"] == "SIMPLE_RADIAL"
    assert scene["matching"] == "exhaustive"
    assert cfg["runs"]["mappers"] == ["incremental", "global"]
    assert len(cfg["runs"]["seeds"]) * len(cfg["runs"]["mappers"]) == 4


@pytest.mark.parametrize("path", sorted((ROOT / "config" / "examples").glob("*.yaml")))
def test_example_configs_validate(path):
    _valid(yaml.safe_load(path.read_text()))


@pytest.mark.parametrize(
    "cfg, key",
    [
        ({"scenes": {"a": {"images": "x", "matchin": "exhaustive"}}}, "matchin"),
        ({"scenes": {"a": {"synthetic": {"num_imagse": 3}}}}, "num_imagse"),
        ({"scenes": {"a": {"images": "x", "max_image_size": "big"}}}, "max_image_size"),
        ({"scenes": {"a": {"images": "x"}}, "runs": {"mappers": ["hierarchical"]}}, "mappers"),
        ({"scenes": {"a": {"images": "x"}}, "runs": {"seeds": [1.5]}}, "seeds"),
        ({"scenes": {"a": {"images": "x", "matching": "vocab_tree"}}}, "matching"),
    ],
)
def test_schema_rejects_typo_or_wrong_type_naming_the_key(cfg, key):
    with pytest.raises(Exception) as err:
        validate(cfg, str(SCHEMA))
    assert key in str(err.value)


@pytest.mark.parametrize("name", ["../evil", "a/b", ".hidden", "x..y", "with space"])
def test_scene_names_that_break_paths_are_rejected(name):
    with pytest.raises(Exception):
        validate({"scenes": {name: {"images": "x"}}}, str(SCHEMA))


def test_a_scene_needs_exactly_one_source():
    with pytest.raises(Exception):
        validate({"scenes": {"a": {"images": "x", "video": "y.mp4"}}}, str(SCHEMA))
    with pytest.raises(Exception):
        validate({"scenes": {"a": {"camera_model": "PINHOLE"}}}, str(SCHEMA))
