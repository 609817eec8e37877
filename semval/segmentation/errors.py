"""The one error type of the segmentation stage."""

from __future__ import annotations

import semval  # noqa: F401  (cv2 before any pycolmap; see semval/__init__.py)


class SegmentationError(ValueError):
    """Bad input to the segmentation stage; the message is one line naming the file and the fix."""
