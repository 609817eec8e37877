"""Finding a model file and proving it is the file its entry describes."""

from __future__ import annotations

import hashlib
from pathlib import Path

import onnxruntime as ort
from onnxruntime.capi.onnxruntime_pybind11_state import Fail, InvalidArgument, InvalidGraph, InvalidProtobuf

from .errors import SegmentationError
from .presets import ModelEntry

PROJECT_ROOT = Path(__file__).resolve().parents[2]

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
    with open(path, "rb") as stream:
        return hashlib.file_digest(stream, "sha256").hexdigest()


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


def open_session(path: Path, options: ort.SessionOptions, providers: list[str]) -> ort.InferenceSession:
    """The onnxruntime session of a verified model file. A matching sha256 proves only that
    the file is the one configured (its sum may have been taken of a cut download), so a
    file onnxruntime cannot load is an error naming it, not onnxruntime's traceback."""
    try:
        return ort.InferenceSession(str(path), options, providers=providers)
    except (InvalidProtobuf, InvalidArgument, InvalidGraph, Fail) as err:
        reason = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise SegmentationError(
            f"model {path}: onnxruntime cannot load the file ({reason}); download or convert it again "
            "(docs/method.md, Segmentation) and fix segmentation.model.sha256 if you set it") from None
