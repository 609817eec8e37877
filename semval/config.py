"""Config validation messages that name the offending key in one line."""

from __future__ import annotations

from pathlib import Path

import jsonschema
import yaml
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT202012


def _registry(schema_dir: Path) -> Registry:
    """The schema files beside the main one, so relative ``$ref``s resolve."""
    resources = []
    for path in schema_dir.glob("*.schema.yaml"):
        contents = yaml.safe_load(path.read_text())
        resources.append((path.name, Resource.from_contents(contents, default_specification=DRAFT202012)))
    return Registry().with_resources(resources)


def config_error(config: dict, schema_path: Path) -> str | None:
    """One line naming the first (most relevant) schema violation of ``config``, or None."""
    schema_path = Path(schema_path)
    schema = yaml.safe_load(schema_path.read_text())
    validator = jsonschema.Draft202012Validator(schema, registry=_registry(schema_path.parent))
    error = jsonschema.exceptions.best_match(validator.iter_errors(config))
    if error is None:
        return None
    key = ".".join(str(p) for p in error.absolute_path) or "(top level)"
    message = error.message if len(error.message) < 300 else error.message[:300] + "..."
    return f"config error at '{key}': {message} (allowed keys and types: workflow/schemas/{schema_path.name})"
