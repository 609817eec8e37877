"""The validation stages have one home, semval/stages.py: no other module of the package
spells out a list of them (issue: one home per concept)."""

from __future__ import annotations

import ast
from pathlib import Path

from semval.stages import BY_NAME, CHECKED_STAGES, CORRECTED_STAGES, FUNNEL_LABELS, MODEL_STAGES, STAGE_NAMES, VALIDATORS

PACKAGE = Path(__file__).resolve().parents[1] / "semval"


def _stage_literals(tree: ast.AST) -> list[tuple[int, list[str]]]:
    """(line, names) of every list, tuple, set or dict literal naming three or more stages."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.List, ast.Tuple, ast.Set)):
            items = node.elts
        elif isinstance(node, ast.Dict):
            items = [key for key in node.keys if key is not None]
        else:
            continue
        names = [item.value for item in items if isinstance(item, ast.Constant) and item.value in BY_NAME]
        if len(names) >= 3:
            found.append((node.lineno, names))
    return found


def test_no_module_but_the_registry_lists_the_stages():
    offenders = [f"{path.relative_to(PACKAGE.parent)}:{line}: {names}"
                 for path in sorted(PACKAGE.rglob("*.py")) if path.name != "stages.py"
                 for line, names in _stage_literals(ast.parse(path.read_text()))]
    assert not offenders, "stage names listed outside semval/stages.py:\n" + "\n".join(offenders)


def test_the_check_finds_a_second_list():
    assert _stage_literals(ast.parse('STAGES = ("raw", "consistent", "static")'))
    assert _stage_literals(ast.parse('TITLES = {"consistent": 1, "static": 2, "validated": 3}'))
    assert not _stage_literals(ast.parse('steps = {"consistent": 1, "static": 2}'))


def test_the_registry_derives_every_view_from_one_order():
    assert STAGE_NAMES[0] == "raw" and STAGE_NAMES[1:] == CHECKED_STAGES
    assert ("raw", *CORRECTED_STAGES) == MODEL_STAGES and "reprojection" not in CORRECTED_STAGES
    assert list(VALIDATORS.values()) == list(CHECKED_STAGES)
    assert set(FUNNEL_LABELS) < set(CHECKED_STAGES) and "validated" not in FUNNEL_LABELS
    assert all(stage.title and stage.note for stage in BY_NAME.values())
