"""Regression: pycolmap loaded before cv2 makes cv2's PNG encoder abort (zlib clash)."""

import subprocess
import sys
from pathlib import Path

import pytest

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
    third_party = [n for n in names if n not in sys.stdlib_module_names]
    assert third_party[0] == "cv2"
    for module in package.rglob("*.py"):
        assert (module.parent / "__init__.py").exists(), f"{module} is outside a package"


def test_the_openblas_kernels_are_pinned_before_numpy_loads_and_a_users_choice_is_kept():
    """pycolmap's and numpy's OpenBLAS choose kernels by the CPU: pinned, hosts with and
    without AVX-512 map the same seed to the same model (semval.pin_blas_kernels)."""
    import os

    if not Path("/proc/cpuinfo").exists():
        pytest.skip("the pin reads the CPU's flags from /proc/cpuinfo (Linux)")
    code = "import semval, os, sys; print(os.environ.get('OPENBLAS_CORETYPE')); print('numpy' in sys.modules)"
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    pinned, numpy_loaded = out.stdout.split()
    flags = next((line.split(":", 1)[1].split() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("flags")), [])
    assert pinned == ("Haswell" if {"avx2", "fma"} <= set(flags) else "None")
    assert numpy_loaded == "True"  # loaded by cv2, after the pin
    kept = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**env, "OPENBLAS_CORETYPE": "Sandybridge"})
    assert kept.stdout.split()[0] == "Sandybridge"


# Light stages (one job per run or per scene) and the libraries their modules must not load:
# each costs a job a tenth to most of a second at start-up (bench/bench_startup.py).
LIGHT_STAGE_MODULES = {
    "semval.cli": ("pandas", "pycolmap", "jsonschema", "open3d", "onnxruntime", "matplotlib"),
    "semval.report.provenance": ("pandas", "open3d", "matplotlib"),
    "semval.report.run_statistics": ("jsonschema", "open3d", "onnxruntime", "matplotlib"),
    "semval.report.tables": ("open3d", "onnxruntime", "matplotlib"),
    "semval.report.point_cloud": ("jsonschema", "open3d", "onnxruntime", "matplotlib"),
    "semval.evaluation.compare": ("jsonschema", "open3d", "onnxruntime", "matplotlib"),
    "semval.evaluation.scoring": ("jsonschema", "open3d", "onnxruntime", "matplotlib"),
    "semval.registration.order": ("jsonschema", "open3d", "onnxruntime", "matplotlib"),
    "semval.registration.verdict": ("jsonschema", "open3d", "onnxruntime", "matplotlib"),
    "semval.semantics.merge": ("pycolmap", "open3d", "onnxruntime", "matplotlib"),
    # load_model and read_run_result serve the light stages; only MappingOptions needs the schema
    "semval.sfm.mapping": ("jsonschema", "yaml", "open3d", "onnxruntime", "matplotlib"),
}


@pytest.mark.parametrize("module", sorted(LIGHT_STAGE_MODULES))
def test_light_stages_do_not_load_libraries_they_do_not_use(module):
    code = f"import sys, {module}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    loaded = set(out.stdout.split()) & set(LIGHT_STAGE_MODULES[module])
    assert not loaded, f"{module} loads {sorted(loaded)}"
