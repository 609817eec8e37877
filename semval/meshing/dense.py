"""Dense MVS of a run where pycolmap has CUDA: undistortion, PatchMatch stereo, fusion.

The seed report meshed COLMAP's fused dense clouds. PatchMatch stereo needs a GPU, which the
PyPI pycolmap wheel does not use: ``envs/requirements-cuda.txt`` installs pycolmap-cuda12 in
its place. The fusion is written as a COLMAP model (``output_type="bin"``): its points are the
fused points and each point's track the images it was fused from, so the mesh stage reads its
rays as it reads a sparse model's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pycolmap

from semval import logger
from semval.config import options_from_config
from semval.io import InputError

CUDA_REQUIREMENTS = "envs/requirements-cuda.txt"


@dataclass(frozen=True)
class DenseOptions:
    """Defaults and their meaning: workflow/schemas/config.schema.yaml, ``dense``."""

    max_image_size: int  # longer image side for undistortion and PatchMatch (0: as ingested)
    geom_consistency: bool  # PatchMatch's geometric consistency pass, and fusion of its maps

    @classmethod
    def from_config(cls, block: dict | None = None) -> DenseOptions:
        return options_from_config(cls, "dense", block)


def has_cuda() -> bool:
    return bool(pycolmap.has_cuda)


def skipped_line() -> str:
    """What a run without CUDA says once, when dense.mode is auto."""
    return (f"dense: skipped, pycolmap reports no CUDA here (on a GPU machine: pip install -r "
            f"{CUDA_REQUIREMENTS}; dense.mode: never silences this line)")


def undistort(model: Path, images: Path, workspace: Path, options: DenseOptions) -> None:
    """COLMAP's dense workspace of ``model``: undistorted images, their model, stereo config."""
    camera_options = pycolmap.UndistortCameraOptions()
    if options.max_image_size:
        camera_options.max_image_size = options.max_image_size
    pycolmap.undistort_images(str(workspace), str(model), str(images), undistort_options=camera_options)


def dense_run(model: Path, images: Path, workspace: Path, fused: Path, options: DenseOptions) -> None:
    """The dense stage: the workspace (depth and normal maps) and the fused points as a model."""
    if not has_cuda():
        raise InputError(f"{workspace}: dense MVS needs pycolmap with CUDA, which this machine's has not; "
                         f"on a GPU machine pip install -r {CUDA_REQUIREMENTS}, or set dense.mode: never")
    undistort(model, images, workspace, options)
    stereo = pycolmap.PatchMatchOptions()
    stereo.max_image_size = options.max_image_size or -1
    stereo.geom_consistency = options.geom_consistency
    pycolmap.patch_match_stereo(str(workspace), options=stereo)
    fused.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.stereo_fusion(str(fused), str(workspace), output_type="bin",
                                 input_type="geometric" if options.geom_consistency else "photometric")
    logger.info(f"{fused}: {rec.num_points3D()} fused points from {rec.num_reg_images()} images")
