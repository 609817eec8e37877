"""Regression: pycolmap loaded before cv2 makes cv2's PNG encoder abort (zlib clash)."""

import subprocess
import sys

SNIPPET = """
import {first}
import pycolmap
import cv2, numpy as np
ok, buf = cv2.imencode('.png', np.arange(64, dtype=np.uint8).reshape(8, 8))
assert ok and len(buf) > 0
print('png ok')
"""


def test_png_encoding_survives_pycolmap_after_semval():
    out = subprocess.run([sys.executable, "-c", SNIPPET.format(first="semval")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "png ok" in out.stdout


def test_every_module_is_inside_the_package_whose_init_imports_cv2_first():
    """Python runs semval/__init__.py before any module of the package, and it imports cv2
    before anything that could load pycolmap, so every process that uses semval is safe."""
    import ast
    import pathlib

    package = pathlib.Path(__file__).resolve().parents[1] / "semval"
    body = ast.parse((package / "__init__.py").read_text()).body
    imports = [node for node in body if isinstance(node, (ast.Import, ast.ImportFrom))]
    names = [alias.name for node in imports for alias in node.names]
    assert "cv2" in names and "pycolmap" not in names
    third_party = [n for n in names if n not in ("logging",)]
    assert third_party[0] == "cv2"
    for module in package.rglob("*.py"):
        assert (module.parent / "__init__.py").exists(), f"{module} is outside a package"
