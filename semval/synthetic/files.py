"""The synthesize stage's files, in a module with no heavy imports (the command line builds
its flags from these fields, semval.stage_files)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from semval.stage_files import path_field


@dataclass(frozen=True, kw_only=True)
class SynthesizeFiles:
    """The rendered synthetic scene."""

    output: Path = path_field("the scene's synthetic/ folder (written)")
