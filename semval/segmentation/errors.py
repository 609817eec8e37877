"""The one error type of the segmentation stage."""

from __future__ import annotations

import semval  # noqa: F401  (cv2 before any pycolmap; see semval/__init__.py)
from semval.io import InputError


class SegmentationError(InputError):
    """Bad input to the segmentation stage; the message is one line naming the file and the fix.

    An InputError, so the command line reports it like every other stage's bad input."""
