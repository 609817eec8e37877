"""Shared fixtures: project paths and a tiny rendered synthetic scene."""

from __future__ import annotations

import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
SCHEMA = ROOT / "workflow" / "schemas" / "config.schema.yaml"
SNAKEMAKE = [sys.executable, "-m", "snakemake", "-s", str(ROOT / "Snakefile")]

# The tests' scene: ~12 images at 320x240 on a quarter of the ring, distinct facades, so
# that COLMAP reconstructs it quickly and reliably.
TINY_SYNTHETIC = {
    "num_images": 12, "width": 320, "height": 240, "path_degrees": 100.0,
    "duplicate_facades": False, "distinguishing_objects": 1, "people": 2, "seed": 3,
}


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    from semval.synthetic.render import render_scene
    from semval.synthetic.scene import SyntheticOptions

    out = tmp_path_factory.mktemp("synthetic") / "scene"
    render_scene(SyntheticOptions.from_config(TINY_SYNTHETIC), out)
    return out


@pytest.fixture(scope="session")
def tiny_database(tiny_scene, tmp_path_factory) -> Path:
    """The tiny scene's features and verified matches (tests copy it: COLMAP writes to what it opens)."""
    from semval.sfm.features import FeatureOptions, build_database
    from semval.synthetic.render import camera_prior, image_names
    from semval.synthetic.scene import SyntheticOptions

    opts = SyntheticOptions.from_config(TINY_SYNTHETIC)
    db = tmp_path_factory.mktemp("db") / "database.db"
    summary = build_database(tiny_scene / "images", image_names(opts), db,
                             FeatureOptions.from_scene({"max_image_size": 320,
                                                        "camera_params": camera_prior(opts, "SIMPLE_RADIAL")}),
                             threads=2)
    assert summary["images"] == 12 and summary["verified_pairs"] >= 11
    return db


@pytest.fixture()
def fresh_copy(tmp_path):
    """Copy a directory into this test's tmp dir (tests never edit session fixtures)."""
    def copy(src: Path) -> Path:
        dst = tmp_path / src.name
        shutil.copytree(src, dst)
        return dst
    return copy


def write_config(tmp_path: Path, scenes: dict, runs: dict, **blocks) -> Path:
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump({"scenes": scenes, "runs": runs, **blocks}))
    return path


def run_snakemake(workdir: Path, config: Path, *extra, timeout: float = 1200) -> subprocess.CompletedProcess:
    cmd = [*SNAKEMAKE, "--directory", str(workdir), "--configfile", str(config), "--cores", "2", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


@dataclass(frozen=True)
class FinishedWorkflow:
    workdir: Path
    config: Path
    process: subprocess.CompletedProcess


@pytest.fixture(scope="session")
def tiny_workflow(tmp_path_factory) -> FinishedWorkflow:
    """The whole workflow run once on the tiny synthetic scene (both mappers, gated and not,
    meshed) beside a scene of noise images that fails (tests read it; they never edit it)."""
    import cv2
    import numpy as np

    workdir = tmp_path_factory.mktemp("workflow")
    noise = workdir / "noise_images"
    noise.mkdir()
    rng = np.random.default_rng(2)
    for i in range(4):
        cv2.imwrite(str(noise / f"n{i}.jpg"), rng.integers(0, 255, (120, 160, 3), np.uint8))
    config = write_config(workdir, {"tiny": {"synthetic": TINY_SYNTHETIC, "max_image_size": 320,
                                             "segmentation": {"chunk_size": 5}},
                                    "noise": {"images": str(noise)}},
                          {"seeds": [0], "mappers": ["incremental", "global"], "gating": ["none", "semantic"]},
                          meshing={"enabled": True})
    return FinishedWorkflow(workdir, config, run_snakemake(workdir, config))
