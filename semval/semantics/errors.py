"""The one error type of the segmentation stage."""

from __future__ import annotations

from semval.io import InputError


class SegmentationError(InputError):
    """Bad input to the segmentation stage; the message is one line naming the file and the fix.

    An InputError, so the command line reports it like every other stage's bad input."""
