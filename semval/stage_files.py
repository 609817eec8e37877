"""A stage's files declared once, as a dataclass of paths: the command line makes one
``--name`` flag per field (help from the field's metadata; required unless it has a
default) and hands the stage one value. A light module: the parser is built for every
command."""

from __future__ import annotations

import argparse
from dataclasses import MISSING, field, fields
from pathlib import Path


def path_field(help: str = "", optional: bool = False):
    """A file of a stage (``optional``: may be left out, None)."""
    return field(default=None if optional else MISSING, metadata={"help": help})


def add_path_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    for f in fields(cls):
        optional = f.default is not MISSING
        parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=Path, required=not optional,
                            default=f.default if optional else None, help=f.metadata.get("help"))


def from_arguments(cls: type, args: argparse.Namespace):
    return cls(**{f.name: getattr(args, f.name) for f in fields(cls)})
