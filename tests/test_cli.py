"""The command line is generated from each stage's declared interface (semval.cli.STAGES):
every subcommand's flags reach its stage function, whose signature stays small."""

from __future__ import annotations

import inspect
import json

import pytest

from semval.cli import STAGES, _resolve, build_parser
from semval.stage_files import flag


def _required_flags(parser) -> list[str]:
    """A value for every required flag and trailing argument of a subcommand."""
    argv = []
    for action in parser._actions:
        if not action.option_strings and action.dest != "help":
            argv += ["item-a", "item-b"]
        elif action.required:
            value = action.choices[0] if action.choices else "7"
            argv += [action.option_strings[0], *([value] * (action.nargs if isinstance(action.nargs, int) else 1))]
    return argv


def _subparsers():
    parser = build_parser()
    return parser, next(a for a in parser._actions if a.dest == "command").choices


@pytest.mark.parametrize("stage", STAGES, ids=[stage.name for stage in STAGES])
def test_every_command_binds_to_its_stage_function(stage):
    parser, subparsers = _subparsers()
    args = parser.parse_args([stage.name, *_required_flags(subparsers[stage.name])])
    positional, keywords = stage.arguments(args)
    function = _resolve(stage.function)
    inspect.signature(function).bind(*positional, **keywords)  # raises TypeError on a mismatch
    assert len(inspect.signature(function).parameters) <= 6, f"{stage.function} takes more than 6 parameters"


def test_a_block_reaches_the_stage_as_its_options_object():
    from semval.sfm.mapping import MappingOptions

    parser, _ = _subparsers()
    args = parser.parse_args(["reconstruct", "--database", "d", "--images", "i", "--output", "o", "--result", "r",
                              "--mapper", "global", "--seed", "3", "--threads", "2",
                              "--options", json.dumps({"min_registered_fraction": 0.5})])
    (files,), blocks = args.stage.arguments(args)
    assert files.seed == 3 and files.mapper == "global" and files.database.name == "d"
    assert blocks["options"] == MappingOptions.from_config({"min_registered_fraction": 0.5})


def test_repeated_and_trailing_arguments_become_lists():
    parser, _ = _subparsers()
    args = parser.parse_args(["compare", "--scene", "s", "--run", "a", "ma", "--run", "b", "mb", "--manifest", "m",
                              "--pairs", "p", "--ranking", "r", "s1.parquet", "s2.parquet"])
    (files,), _ = args.stage.arguments(args)
    assert {run: path.name for run, path in files.models().items()} == {"a": "ma", "b": "mb"}
    assert [p.name for p in files.statistics] == ["s1.parquet", "s2.parquet"]
    args = parser.parse_args(["compare", "--scene", "s", "--manifest", "m", "--pairs", "p", "--ranking", "r"])
    (files,), _ = args.stage.arguments(args)
    assert files.run == [] and files.statistics == []


def test_a_missing_file_flag_is_refused_naming_it(capsys):
    parser, _ = _subparsers()
    with pytest.raises(SystemExit):
        parser.parse_args(["points-all", "--model", "m", "--output", "o"])
    assert flag("observations") in capsys.readouterr().err
