"""The config schema: one-line messages naming the offending key, and its defaults.

``workflow/schemas/config.schema.yaml`` is the one place where defaults live. The Snakefile
validates the config against it (Snakemake fills the defaults); the stages' options
classes take the filled blocks, and code that builds options without Snakemake (tests,
benchmarks) fills a block here from the same schema, so no second default exists.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

if TYPE_CHECKING:
    import jsonschema
    from referencing import Registry

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "workflow" / "schemas"
CONFIG_SCHEMA = SCHEMA_DIR / "config.schema.yaml"
# libyaml's loader where PyYAML has it: every job reads the schema for its defaults, and the
# pure-Python loader takes a third of a second for it.
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
SEGMENTATION_SCHEMA = SCHEMA_DIR / "segmentation.schema.yaml"


@functools.cache
def _load_yaml(path: Path):
    """A schema file, parsed once per process (a job fills several blocks' defaults); callers
    only read it."""
    return yaml.load(Path(path).read_text(), Loader=_LOADER)


@functools.cache
def _registry(schema_dir: Path) -> Registry:
    """The schema files beside the main one, so relative ``$ref``s resolve."""
    from referencing import Registry, Resource
    from referencing.jsonschema import DRAFT202012

    resources = []
    for path in schema_dir.glob("*.schema.yaml"):
        contents = _load_yaml(path)
        resources.append((path.name, Resource.from_contents(contents, default_specification=DRAFT202012)))
    return Registry().with_resources(resources)


# What the workflow writes directly under results/, beside the scenes' folders (the
# aggregate rules' outputs, logs and benchmarks): no scene can have one of these names.
RESULTS_ENTRIES = ("benchmarks", "logs", "report", "statistics.parquet")


def config_error(config: dict, schema_path: Path = CONFIG_SCHEMA) -> str | None:
    """One line naming the first (most relevant) violation of ``config``, or None: of the
    schema, then of the scene rules it cannot express."""
    import jsonschema

    schema_path = Path(schema_path)
    error = jsonschema.exceptions.best_match(_checking_validator(schema_path).iter_errors(config))
    if error is None:
        return next(filter(None, (_scene_error(name, scene) for name, scene in sorted(config["scenes"].items()))),
                    None)
    key = ".".join(str(p) for p in error.absolute_path) or "(top level)"
    message = error.message if len(error.message) < 300 else error.message[:300] + "..."
    return f"config error at '{key}': {message} (allowed keys and types: workflow/schemas/{schema_path.name})"


def _scene_error(name: str, scene: Mapping[str, Any]) -> str | None:
    """A scene setting that would be ignored or overwrite another's outputs, as one line."""
    key = f"config error at 'scenes.{name}"
    if name.lower() in RESULTS_ENTRIES:  # lower: a disk that ignores letter case mixes them up
        return (f"{key}': results/{name} would be the workflow's own output for all scenes "
                f"({', '.join(RESULTS_ENTRIES)}); rename the scene")
    segmentation = scene.get("segmentation") or {}
    if segmentation.get("masks") is not None and "model" in segmentation:
        return (f"{key}.segmentation': both `masks` and `model` are set, and masks switch the model off; "
                "keep one of them")
    if "synthetic" in scene and "ground_truth" in scene:
        return (f"{key}.ground_truth': a synthetic scene is scored against its own rendered cameras; "
                "remove `ground_truth:`")
    return None


@functools.cache
def _checking_validator(schema_path: Path) -> jsonschema.protocols.Validator:
    import jsonschema

    return jsonschema.Draft202012Validator(_load_yaml(schema_path), registry=_registry(schema_path.parent))


@functools.cache
def _filling_validator(schema_path: Path) -> jsonschema.protocols.Validator:
    """A validator that also sets every ``default`` of an object's properties, as Snakemake's
    ``validate(set_default=True)`` does."""
    import jsonschema

    base = jsonschema.Draft202012Validator
    check_properties = base.VALIDATORS["properties"]

    def properties_with_defaults(validator, properties, instance, schema):
        if validator.is_type(instance, "object"):
            for name, sub in properties.items():
                if isinstance(sub, dict) and "default" in sub:
                    instance.setdefault(name, copy.deepcopy(sub["default"]))
        yield from check_properties(validator, properties, instance, schema)

    filling = jsonschema.validators.extend(base, {"properties": properties_with_defaults})
    return filling(_load_yaml(schema_path), registry=_registry(schema_path.parent))


def with_defaults(config: Mapping[str, Any], schema_path: Path = CONFIG_SCHEMA) -> dict:
    """A copy of ``config`` with the schema's defaults filled in; a schema violation is an error."""
    filled = copy.deepcopy(dict(config))
    if (problem := config_error(filled, schema_path)) is not None:
        raise ValueError(problem)
    _filling_validator(Path(schema_path)).validate(filled)
    return filled


_PLACEHOLDER_SCENE = {"images": "."}


def block_defaults(block: str, values: Mapping[str, Any] | None = None) -> dict:
    """The config block ``block`` with ``values`` set and every other key at its schema default."""
    values = dict(values or {})
    if block == "scene":  # settings without a source take a placeholder one, to pass the schema
        sourced = {"images", "video", "synthetic"} & set(values)
        scene = values if sourced else {**_PLACEHOLDER_SCENE, **values}
        return with_defaults({"scenes": {"scene": scene}})["scenes"]["scene"]
    if block == "synthetic":
        return with_defaults({"scenes": {"scene": {"synthetic": values}}})["scenes"]["scene"]["synthetic"]
    if block == "segmentation":  # its own schema file, which Snakemake's validate does not fill
        filled = copy.deepcopy(values)
        _filling_validator(SEGMENTATION_SCHEMA).validate(filled)
        return filled
    top = sorted(set(_load_yaml(CONFIG_SCHEMA)["properties"]) - {"scenes"})
    if block not in top:  # the top-level blocks are the schema's own
        raise KeyError(f"no config block '{block}' (blocks: {', '.join([*top, 'scene', 'synthetic', 'segmentation'])})")
    return with_defaults({"scenes": {"scene": dict(_PLACEHOLDER_SCENE)}, block: values})[block]


@functools.cache
def _defaults(block: str) -> dict:
    return block_defaults(block, {})


def stage_settings(block: str, values: Mapping[str, Any] | None, keys) -> dict:
    """The settings among ``keys`` of config block ``block`` that differ from the schema's
    defaults: what a rule hands its stage (which fills the defaults back). A rule's params
    name only what its stage reads, so that neither another key nor a default written out
    reruns it."""
    values = dict(values or {})
    defaults = _defaults(block)
    missing = object()
    return {key: values[key] for key in keys
            if key in values and values[key] != defaults.get(key, missing)}


def _is_default(value: Any, default: Any) -> bool:
    """``value`` is the schema's default, of its JSON type item by item (``true`` is not the
    integer 1, ``[true]`` not ``[1]``)."""
    if isinstance(value, list | dict) or isinstance(default, list | dict):
        if type(value) is not type(default) or len(value) != len(default):
            return False
        if isinstance(value, dict):
            return value.keys() == default.keys() and all(_is_default(value[k], default[k]) for k in value)
        return all(_is_default(v, d) for v, d in zip(value, default))
    numbers = (int, float)
    if isinstance(value, bool) or isinstance(default, bool) or not isinstance(value, numbers):
        return type(value) is type(default) and value == default
    return isinstance(default, numbers) and value == default


def _filled_with_defaults(block: str, values: Mapping[str, Any]) -> dict | None:
    """A top-level block's ``values`` with its defaults filled, when every value given is its
    default: such a block is valid by construction, so no validator is needed (the workflow hands
    its stages full blocks, mostly defaults, and a light job need not import jsonschema). None
    when a value must be checked."""
    properties = _load_yaml(CONFIG_SCHEMA)["properties"].get(block, {}).get("properties", {})
    defaults = {key: sub["default"] for key, sub in properties.items() if "default" in sub}
    if not defaults or len(defaults) < len(properties) or any(
            key not in defaults or not _is_default(value, defaults[key]) for key, value in values.items()):
        return None
    return copy.deepcopy({**defaults, **values})


def options_from_config(cls: type, block: str, values: Mapping[str, Any] | None = None):
    """An options dataclass from config block ``block``: the given ``values``, the schema's
    defaults for the rest; keys the class has no field for are left to other stages."""
    values = dict(values or {})
    filled = _filled_with_defaults(block, values)
    if filled is None:
        filled = block_defaults(block, values)
    names = {field.name for field in dataclasses.fields(cls)}
    return cls(**{key: value for key, value in filled.items() if key in names})
