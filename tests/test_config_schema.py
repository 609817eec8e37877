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


def test_validation_defaults_match_the_stage_and_reach_it_through_the_cli(monkeypatch):
    from dataclasses import asdict

    import semval.validation
    from semval.__main__ import build_parser
    from semval.validation import ValidationOptions

    cfg = _valid(yaml.safe_load((ROOT / "config" / "config.yaml").read_text()))
    assert cfg["validation"] == asdict(ValidationOptions())
    seen = {}
    monkeypatch.setattr(semval.validation, "validate_run", lambda *args: seen.setdefault("options", args[-1]))
    args = build_parser().parse_args([
        "validate", "--scene", "s", "--run", "r", "--model", "m", "--result", "x.json", "--labels", "l",
        "--run-dir", "d", "--min-track-length", "3", "--occlusion-tolerance-fraction", "0.05",
        "--reprojection-point-threshold", "0.6", "--outlier-z", "5", "--occlusion-min-fraction", "0.5",
        "--surface-cell-fraction", "0.025"])
    args.func(args)
    options = seen["options"]
    assert options == ValidationOptions(3, 0.05, 0.6, 5.0, 0.5, 0.025)
    assert options.planes().cell_fraction == 0.025
    assert options.occlusion().min_fraction == 0.5 and options.occlusion().min_occluded is None
    required = ["validate", "--scene", "s", "--run", "r", "--model", "m", "--result", "x.json", "--labels", "l",
                "--run-dir", "d"]
    seed_rule = build_parser().parse_args([*required, "--any-occluded-observation"])
    assert seed_rule.occlusion_min_fraction is None
    seen.clear()
    defaults = build_parser().parse_args(required)
    defaults.func(defaults)
    assert seen["options"] == ValidationOptions()
    assert ValidationOptions(occlusion_min_fraction=None).occlusion().min_occluded == 1
    assert options.occlusion().tolerance_fraction == 0.05
    assert options.reprojection().image_z == 5.0 and options.reprojection().point_threshold == 0.6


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
