"""The config schema: defaults, and rejection of typos and wrong types naming the key."""

import copy
from pathlib import Path

import pytest
import yaml
from conftest import ROOT, SCHEMA
from snakemake.exceptions import WorkflowError
from snakemake.utils import validate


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


def test_validation_block_reaches_the_stage_whole_through_the_cli(monkeypatch):
    import json

    import semval.validation.stage as stage
    from semval.cli import build_parser

    cfg = _valid(yaml.safe_load((ROOT / "config" / "config.yaml").read_text()))
    block = {**cfg["validation"], "min_track_length": 3, "outlier_z": 5.0, "surface_cell_fraction": 0.025}
    seen = {}
    monkeypatch.setattr(stage, "validate_run", lambda *args, **kwargs: seen.setdefault("args", (args, kwargs)))
    outputs = [arg for name in stage.ValidationOutputs.names() for arg in (f"--{name.replace('_', '-')}", name)]
    args = build_parser().parse_args([
        "validate", "--scene", "s", "--run", "r", "--model", "m", "--result", "x.json", "--labels", "l",
        "--options", json.dumps(block), *outputs])
    args.stage.call(args)
    (files, written), blocks = seen["args"]
    options = blocks["options"]
    assert files.scene == "s" and files.model.name == "m" and blocks["segmentation"] == {}
    assert options == stage.ValidationOptions(**block)
    assert written.ply_validated.name == "ply_validated" and written.model("static").name == "static"
    assert options.planes().cell_fraction == 0.025
    assert options.occlusion().min_fraction == cfg["validation"]["occlusion_min_fraction"]
    assert options.reprojection().image_z == 5.0
    # a block the rule did not fill (tests, benchmarks) takes the schema's defaults, the same as Snakemake's
    assert stage.ValidationOptions.from_config({}) == stage.ValidationOptions(**cfg["validation"])
    seed_rule = stage.ValidationOptions.from_config({"occlusion_min_fraction": None})
    assert seed_rule.occlusion().min_fraction is None


def test_defaults_live_only_in_the_schema():
    """No options class repeats a default of its config block, and semval.config fills a
    block exactly as Snakemake's validate does."""
    from dataclasses import MISSING, fields

    from semval.config import block_defaults
    from semval.evaluation.options import EvaluationOptions
    from semval.registration.verdict import RegistrationOptions
    from semval.semantics.config import SegmentationConfig
    from semval.sfm.features import FeatureOptions
    from semval.sfm.gating import GatingOptions
    from semval.synthetic.scene import SyntheticOptions
    from semval.validation.occlusion import OcclusionOptions
    from semval.validation.reprojection import ReprojectionOptions
    from semval.validation.stage import ValidationOptions
    from semval.validation.surfaces import PlaneOptions

    blocks = {ValidationOptions: "validation", FeatureOptions: "scene", SyntheticOptions: "synthetic",
              GatingOptions: "gating", EvaluationOptions: "evaluation", SegmentationConfig: "segmentation",
              RegistrationOptions: "registration"}
    for cls, block in blocks.items():
        defaulted = [f.name for f in fields(cls) if f.default is not MISSING or f.default_factory is not MISSING]
        assert not defaulted, f"{cls.__name__} repeats schema defaults: {defaulted}"
        assert {f.name for f in fields(cls)} <= set(block_defaults(block)) | {"classes", "mapping", "groups",
                                                                                "masks"}
    # the validators' options: the fields fed by config keys have no default of their own
    for cls, keyed in {OcclusionOptions: ("tolerance_fraction", "min_fraction"),
                       ReprojectionOptions: ("point_threshold", "image_z"), PlaneOptions: ("cell_fraction",)}.items():
        for field in fields(cls):
            if field.name in keyed:
                assert field.default is MISSING, f"{cls.__name__}.{field.name} has a default"
    assert not any(f.name == "tolerance_fraction" for f in fields(ReprojectionOptions)), \
        "the reprojection check takes the occlusion check's tolerance"

    cfg = {"scenes": {"a": {"synthetic": {"num_images": 5}}, "b": {"images": "x"}}}
    snakemake_filled = _valid(cfg)
    for block in ("runs", "gating", "validation", "registration", "evaluation", "threads"):
        assert block_defaults(block) == snakemake_filled[block]
    assert block_defaults("synthetic", {"num_images": 5}) == snakemake_filled["scenes"]["a"]["synthetic"]
    assert block_defaults("scene", {"images": "x"}) == snakemake_filled["scenes"]["b"]


def test_cli_gives_no_setting_a_default():
    """Settings reach a stage only as config blocks; its flags are paths, ids and threads."""
    from semval.cli import STAGES, build_parser

    parser = build_parser()
    subparsers = next(a for a in parser._actions if a.dest == "command").choices
    blocks = {stage.name: {block.flag for block in stage.blocks} for stage in STAGES}
    for name, sub in subparsers.items():
        for action in sub._actions:
            flag = action.dest
            if flag == "help" or flag in blocks[name]:
                continue
            assert action.default in (None, [], False) or action.required or isinstance(action.default, Path), \
                f"semval {name} --{flag} has a default {action.default!r}"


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
    with pytest.raises(WorkflowError) as err:
        validate(cfg, str(SCHEMA))
    assert key in str(err.value)


@pytest.mark.parametrize("name", ["../evil", "a/b", ".hidden", "x..y", "with space"])
def test_scene_names_that_break_paths_are_rejected(name):
    with pytest.raises(WorkflowError):
        validate({"scenes": {name: {"images": "x"}}}, str(SCHEMA))


def test_a_scene_needs_exactly_one_source():
    with pytest.raises(WorkflowError):
        validate({"scenes": {"a": {"images": "x", "video": "y.mp4"}}}, str(SCHEMA))
    with pytest.raises(WorkflowError):
        validate({"scenes": {"a": {"camera_model": "PINHOLE"}}}, str(SCHEMA))


def test_the_configuration_reference_is_generated_from_the_schema_as_it_is():
    from semval.config_reference import REFERENCE, render

    assert REFERENCE.read_text() == render(), "docs/configuration.md is stale: run python -m semval.config_reference"
    assert "`validation.outlier_z`" in render() and "`scenes.NAME.segmentation.groups`" in render()


def test_a_stage_is_handed_only_the_settings_it_reads_that_differ_from_the_defaults():
    from semval.config import stage_settings

    scene = {"images": "photos", "max_image_size": 1600, "camera_model": "PINHOLE", "order": "none"}
    assert stage_settings("scene", scene, ("camera_model", "max_image_size", "fps")) == {"camera_model": "PINHOLE"}
    segmentation = {"strategy": "tile", "groups": {"dynamic": ["person"]}, "flip": True}
    assert stage_settings("segmentation", segmentation, ("strategy", "flip")) == {"flip": True}


TOP_LEVEL_BLOCKS = sorted(set(yaml.safe_load(SCHEMA.read_text())["properties"]) - {"scenes"})


@pytest.mark.parametrize("block", TOP_LEVEL_BLOCKS)
def test_a_block_of_defaults_is_filled_as_the_validator_fills_it(block):
    """The stages' options skip the validator for a block of defaults (what the workflow hands
    them): the filling must equal the validator's, with no value given, all given, or some."""
    from semval.config import _defaults, _filled_with_defaults, block_defaults

    defaults = _defaults(block)
    first = dict(list(defaults.items())[:1])
    for given in ({}, defaults, first):
        assert _filled_with_defaults(block, given) == block_defaults(block, given)


def test_a_value_other_than_its_default_is_still_checked_naming_the_key():
    from semval.evaluation.options import EvaluationOptions
    from semval.registration.verdict import RegistrationOptions

    assert EvaluationOptions.from_config({"threshold_fraction": 0.1}).threshold_fraction == 0.1
    with pytest.raises(ValueError, match="evaluation.threshold_fraction"):
        EvaluationOptions.from_config({"threshold_fraction": "0.05"})
    # 1 equals true in Python, but is not the schema's boolean
    assert RegistrationOptions.from_config().order_free is True
    with pytest.raises(ValueError, match="registration.order_free"):
        RegistrationOptions.from_config({"order_free": 1})
    with pytest.raises(ValueError, match="no_such_key"):
        EvaluationOptions.from_config({"no_such_key": 1})


def test_a_list_of_defaults_is_checked_item_by_item_and_copied():
    from semval.config import _defaults, _filled_with_defaults

    seeds = _defaults("runs")["seeds"]
    assert _filled_with_defaults("runs", {"seeds": [bool(s) for s in seeds]}) is None  # [false, true] != [0, 1]
    given = {"seeds": list(seeds)}
    filled = _filled_with_defaults("runs", given)
    filled["seeds"].append(99)
    assert given["seeds"] == seeds
