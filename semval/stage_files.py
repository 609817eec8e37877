"""A stage's files declared once, as a dataclass: its inputs and outputs, and the few values
that say which job it is (scene, run, seed, threads). The command line makes one flag per
field (help from the field's metadata; required unless it has a default) and hands the stage
one value of the class; its settings come as config blocks beside it (semval.cli). A light
module: the parser is built for every command."""

from __future__ import annotations

import argparse
from dataclasses import MISSING, field, fields
from pathlib import Path


def path_field(help: str = "", optional: bool = False, flag: str | None = None):
    """A file or folder of a stage (``optional``: may be left out, None; ``flag``: its flag
    where the field's name would read badly in Python)."""
    metadata = {"help": help, "type": Path} | ({"flag": flag} if flag else {})
    return field(default=None if optional else MISSING, metadata=metadata)


def paths_field(help: str = "", positional: bool = False, optional: bool = False):
    """Several files: ``--name A B ...`` (``optional``: may be left out, None), or with
    ``positional`` the command's trailing arguments (any number)."""
    if positional:
        return field(default_factory=list, metadata={"help": help, "type": Path, "positional": True})
    return field(default=None if optional else MISSING, metadata={"help": help, "type": Path, "nargs": "+"})


def value_field(help: str = "", type: type = str, choices: tuple[str, ...] | None = None):
    """A value that names the job: a scene, a run, a seed, a thread count."""
    return field(metadata={"help": help, "type": type, "choices": choices})


def pairs_field(help: str = ""):
    """A flag given once per pair (``--run RUN MODEL --run ...``): the list of the pairs, none
    when it is left out."""
    return field(default_factory=list, metadata={"help": help, "type": str, "pairs": True})


def flag(name: str) -> str:
    """The flag of a field: ``--output-dir`` for ``output_dir``."""
    return f"--{name.replace('_', '-')}"


def add_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """One flag (or the trailing arguments) per field of ``cls``."""
    for f in fields(cls):
        meta = f.metadata
        required = f.default is MISSING and f.default_factory is MISSING
        kind, help = meta.get("type", Path), meta.get("help")
        if meta.get("positional"):
            parser.add_argument(f.name, type=kind, nargs="*", help=help)
        elif meta.get("pairs"):
            parser.add_argument(flag(f.name), dest=f.name, type=kind, action="append", nargs=2, default=None,
                                help=help)
        else:
            parser.add_argument(meta.get("flag", flag(f.name)), dest=f.name, type=kind, required=required,
                                nargs=meta.get("nargs"), choices=meta.get("choices"),
                                default=None if required else f.default, help=help)


def from_arguments(cls: type, args: argparse.Namespace):
    """The value of ``cls`` the parsed flags give (an omitted pairs flag: no pairs)."""
    values = {}
    for f in fields(cls):
        value = getattr(args, f.name)
        values[f.name] = f.default_factory() if value is None and f.default_factory is not MISSING else value
    return cls(**values)
