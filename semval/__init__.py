"""Semantic validation of COLMAP Structure-from-Motion reconstructions.

cv2 is imported first on purpose: loading pycolmap before cv2 in one process makes
cv2's PNG encoder abort with ``free(): invalid pointer`` (a zlib clash between the two
wheels). Every module of this package imports ``semval`` first, so any process that uses
the package gets the safe order. ``tests/test_import_order.py`` guards it.
"""

import logging

import cv2  # noqa: F401  (must precede pycolmap; see module docstring)

__version__ = "0.1.0"

# The package's one logger; semval.runner gives it a handler for each stage's log.
logger = logging.getLogger("semval")
