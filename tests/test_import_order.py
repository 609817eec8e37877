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


def test_every_stage_module_imports_semval_before_pycolmap():
    """Each module that imports pycolmap imports semval first (the safe order)."""
    import pathlib

    package = pathlib.Path(__file__).resolve().parents[1] / "semval"
    for module in package.rglob("*.py"):
        lines = [line.strip() for line in module.read_text().splitlines()]
        imports = [i for i, line in enumerate(lines) if line.startswith(("import pycolmap", "from pycolmap"))]
        if not imports:
            continue
        first_semval = next((i for i, line in enumerate(lines)
                             if line.startswith("import semval") or line.startswith("from semval")), None)
        assert first_semval is not None and first_semval < imports[0], module
