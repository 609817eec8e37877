"""The configuration reference (docs/configuration.md), generated from the config schema.

Every key with its type, default, the rules it feeds (``x-feeds``: what changing it reruns)
and its description, so that the reference cannot drift from the schema: a test compares the
file with :func:`render`. Regenerate with ``python -m semval.config_reference``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import yaml

from semval.config import CONFIG_SCHEMA, SEGMENTATION_SCHEMA

REFERENCE = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"

INTRO = """\
# Configuration reference

Generated from `workflow/schemas/config.schema.yaml` and `segmentation.schema.yaml` by
`python -m semval.config_reference` (a test fails when this page is stale). The schema is the
one place where a default lives; a typo or a wrong type stops the run with one line naming
the key.

**What a change reruns.** The *feeds* column names the rules whose params carry the key.
Changing the key after a finished run reruns those rules, what follows them in the rule
graph, and the provenance record (`results/report/provenance.json`, which holds the
resolved config) with the two tables that embed it (`statistics.parquet` and its Markdown,
and the report). Nothing else: `tests/test_reruns.py` changes every key below after a
finished run and compares what `snakemake -n` plans with this column. A key written out at
its default reruns no stage (only the provenance record, which keeps the config as written).
In particular:

- a thread count and `features.chunk_size` rerun nothing but the provenance record (the
  extraction chunks are merged into the same database for any chunking);
- a segmentation setting reruns segmentation and what reads the label maps (validation, and
  with `runs.gating: semantic` the gate and the gated runs' mapping), never ingest, features
  or an ungated run's mapping; `groups` reruns no segmentation;
- a scene's camera, SIFT or matching setting reruns the extraction too: its chunk databases
  are temporary, and the features job needs them again;
- `evaluation.threshold_fraction` reruns the verdict (its ground-truth columns), and so the
  repair that reads the verdict's tables;
- a run or scene taken out of the config reruns only the tables that gathered it.
"""


def _resolve(node: dict, schemas: dict) -> dict:
    ref = node.get("$ref")
    if ref is None:
        return node
    target = schemas["segmentation"] if ref.startswith("segmentation") else schemas["config"]["$defs"][ref.split("/")[-1]]
    return {**target, **{key: value for key, value in node.items() if key != "$ref"}}


def _type(node: dict) -> str:
    if "enum" in node:
        return " \\| ".join(f"`{json.dumps(value) if isinstance(value, bool) else value}`" for value in node["enum"])
    if "oneOf" in node:
        return " or ".join(_type(option) for option in node["oneOf"])
    kind = node.get("type", "")
    return " or ".join(kind) if isinstance(kind, list) else kind


def _cell(text) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _rows(node: dict, path: tuple[str, ...], feeds: list[str] | None, schemas: dict):
    """(key, type, default, feeds, description) of every leaf under ``node``."""
    node = _resolve(node, schemas)
    feeds = node.get("x-feeds", feeds)
    properties = node.get("properties") if node.get("type") == "object" else None
    if not properties:
        default = f"`{json.dumps(node['default'])}`" if "default" in node else ""
        yield ".".join(path), _type(node), default, ", ".join(f"`{rule}`" for rule in feeds or []) or "nothing", \
            _cell(node.get("description", ""))
        return
    for key, sub in properties.items():
        yield from _rows(sub, (*path, key), feeds, schemas)


def _section(title: str, node: dict, path: tuple[str, ...], schemas: dict) -> str:
    node = _resolve(node, schemas)
    lines = [f"## `{title}`", ""]
    if node.get("description"):
        lines += [_cell(node["description"]), ""]
    lines += ["| key | type | default | feeds | description |", "|---|---|---|---|---|"]
    for key, kind, default, feeds, description in _rows(node, path, None, schemas):
        lines.append(f"| `{key}` | {kind} | {default} | {feeds} | {description} |")
    return "\n".join(lines) + "\n"


def render() -> str:
    """The reference page, from the schema files as they are."""
    schemas = {"config": yaml.safe_load(CONFIG_SCHEMA.read_text()),
               "segmentation": yaml.safe_load(SEGMENTATION_SCHEMA.read_text())}
    config = schemas["config"]
    scenes = config["properties"]["scenes"]
    sections = [INTRO, _section("scenes.NAME", scenes["additionalProperties"], ("scenes", "NAME"), schemas)]
    sections += [_section(name, node, (name,), schemas)
                 for name, node in config["properties"].items() if name != "scenes"]
    return "\n".join(sections)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="write the configuration reference from the config schema")
    parser.add_argument("--output", type=Path, default=REFERENCE)
    args = parser.parse_args(argv)
    args.output.write_text(render())


if __name__ == "__main__":
    main()
