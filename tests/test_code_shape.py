"""The package's functions stay short enough to read in one screen (issue: long functions)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "semval"
MAX_LINES = 80


def _long_functions(source: str, name: str) -> list[str]:
    return [f"{name}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for node in ast.walk(ast.parse(source))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_LINES]


def test_no_function_in_the_package_is_over_80_lines():
    found = [hit for path in sorted(PACKAGE.rglob("*.py"))
             for hit in _long_functions(path.read_text(), str(path.relative_to(PACKAGE.parent)))]
    assert not found, "functions over 80 lines:\n" + "\n".join(found)


def test_the_check_sees_a_long_function():
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    assert _long_functions(f"def f():\n{body}\n", "x.py") == ["x.py:1 f (81 lines)"]
    assert not _long_functions("def g():\n    return 1\n", "x.py")
