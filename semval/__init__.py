"""Semantic validation of COLMAP Structure-from-Motion reconstructions.

cv2 is imported first on purpose: loading pycolmap before cv2 in one process makes
cv2's PNG encoder abort with ``free(): invalid pointer`` (a zlib clash between the two
wheels). Every module of this package imports ``semval`` first, so any process that uses
the package gets the safe order. ``tests/test_import_order.py`` guards it.

Before either loads, the OpenBLAS kernels are pinned (:func:`pin_blas_kernels`).
"""

import logging
import os
import platform

BLAS_CORETYPE = "OPENBLAS_CORETYPE"


def pin_blas_kernels() -> str | None:
    """Pin the kernels of the OpenBLAS that pycolmap and numpy bundle, before either loads.

    OpenBLAS picks its kernels by the CPU it loads on. A host with AVX-512 (SkylakeX kernels)
    and one without round the mappers' linear algebra differently: measured on a 36-image
    square, one global run's seed gave another model (13,110 against 13,064 points, camera
    centres apart in the third decimal). Every x86-64 CPU with AVX2 and FMA runs the Haswell
    kernels, so such hosts agree. A value the user set is kept; other CPUs keep their own.
    Returns the core type in force (None: the CPU's own).
    """
    if BLAS_CORETYPE not in os.environ and platform.machine() in ("x86_64", "AMD64"):
        try:
            with open("/proc/cpuinfo") as cpuinfo:
                flags = next((line.split(":", 1)[1].split() for line in cpuinfo if line.startswith("flags")), [])
        except OSError:
            flags = []
        if {"avx2", "fma"} <= set(flags):
            os.environ[BLAS_CORETYPE] = "Haswell"
    return os.environ.get(BLAS_CORETYPE)


pin_blas_kernels()

import cv2  # noqa: E402, F401  (must precede pycolmap; see module docstring)

__version__ = "0.1.0"

# The package's one logger; semval.runner gives it a handler for each stage's log.
logger = logging.getLogger("semval")
