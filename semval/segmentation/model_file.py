"""Finding a model file and proving it is the file its entry describes."""

from __future__ import annotations

import hashlib
from pathlib import Path

import semval  # noqa: F401  (cv2 before any pycolmap; see semval/__init__.py)

from .errors import SegmentationError
from .presets import ModelEntry

PROJECT_ROOT = Path(semval.__file__).resolve().parents[1]

# (resolved path, mtime_ns, size) -> sha256; a job verifies each model file once.
_VERIFIED: dict[tuple[str, int, int], str] = {}


def model_search_paths(entry: ModelEntry, project_root: Path = PROJECT_ROOT) -> list[Path]:
    """Explicit path first; else the shared models beside the project, then resources/models."""
    if entry.path is not None:
        explicit = Path(entry.path)
        return [explicit if explicit.is_absolute() else project_root / explicit]
    return [project_root.parent / "shared" / "models" / entry.file,
            project_root / "resources" / "models" / entry.file]


def locate_model(entry: ModelEntry, project_root: Path = PROJECT_ROOT) -> Path:
    candidates = model_search_paths(entry, project_root)
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    tried = ", ".join(str(c) for c in candidates)
    raise SegmentationError(
        f"model file for '{entry.name}' not found (tried {tried}); put {entry.file} in "
        f"resources/models/ or set segmentation.model.path")


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def verify_model(path: Path, expected_sha256: str) -> None:
    """Raise unless ``path`` hashes to ``expected_sha256``; cached per path, mtime and size."""
    stat = path.stat()
    key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    actual = _VERIFIED.get(key) or sha256_of(path)
    if actual != expected_sha256.lower():
        raise SegmentationError(
            f"checksum mismatch for model {path}: expected sha256 {expected_sha256}, got {actual}; "
            f"replace the file or fix segmentation.model.sha256")
    _VERIFIED[key] = actual
