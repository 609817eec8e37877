"""A run that registers few of its images says so (status partial), and the incremental mapper
first retries with relaxed initialisation, which a forward street walk needs."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from conftest import SHARED

from semval.sfm.features import FeatureOptions, build_database
from semval.sfm.mapping import MappingOptions, reconstruct

pytestmark = pytest.mark.slow

CAMVID = SHARED / "data" / "camvid-0016E5" / "images"


@pytest.mark.skipif(not CAMVID.is_dir(), reason="needs ../shared/data/camvid-0016E5 (the real street walk)")
def test_a_forward_street_walk_registers_after_the_relaxed_retry(tmp_path):
    """Every 4th CamVid frame: 26 frames of a car driving forward. COLMAP's default
    initialisation registers 2 of them (seed 0), the relaxed retry all."""
    images = tmp_path / "images"
    images.mkdir()
    names = sorted(p.name for p in CAMVID.iterdir())[::4]
    for name in names:
        shutil.copyfile(CAMVID / name, images / name)
    build_database(images, names, tmp_path / "database.db",
                   FeatureOptions.from_scene({"max_image_size": 480, "matching": "sequential", "overlap": 10}),
                   threads=2)
    result = reconstruct(tmp_path / "database.db", images, tmp_path / "sparse", "incremental", 0, threads=1)
    assert result.retry.startswith(f"the default initialisation registered 2 of {len(names)} images")
    assert result.status == "ok" and result.registered_images == len(names), result
    # Without the retry's relaxation the run is partial, and says why.
    no_relief = MappingOptions.from_config({"retry_init_min_tri_angle": 16, "retry_init_min_num_inliers": 100,
                                            "retry_abs_pose_min_num_inliers": 30,
                                            "retry_init_max_forward_motion": 0.95})
    stuck = reconstruct(tmp_path / "database.db", images, tmp_path / "stuck", "incremental", 0, threads=1,
                        options=no_relief)
    assert stuck.status == "partial" and stuck.registered_images == 2
    assert stuck.reason == f"registered 2 of {len(names)} images (fewer than mapping.min_registered_fraction 0.5)"


def test_images_no_other_image_matches_make_a_partial_run(tiny_scene, tmp_path):
    images = tmp_path / "images"
    shutil.copytree(tiny_scene / "images", images)
    names = sorted(p.name for p in images.iterdir())
    rng = np.random.default_rng(0)
    for k in range(4):  # noise: matches nothing
        cv2.imwrite(str(images / f"noise_{k}.jpg"), rng.integers(0, 255, (240, 320, 3), np.uint8))
    names += [f"noise_{k}.jpg" for k in range(4)]
    build_database(images, names, tmp_path / "database.db", FeatureOptions.from_scene({"max_image_size": 320}),
                   threads=2)
    strict = MappingOptions.from_config({"min_registered_fraction": 0.9})
    result = reconstruct(tmp_path / "database.db", images, tmp_path / "sparse", "incremental", 0, threads=1,
                         options=strict)
    assert result.status == "partial" and result.registered_images == 12
    assert "registered 12 of 16 images" in result.reason and result.retry
    # the default fraction (half) counts 12 of 16 as a whole run, and no retry is made
    whole = reconstruct(tmp_path / "database.db", images, tmp_path / "whole", "incremental", 0, threads=1)
    assert whole.status == "ok" and whole.registered_images == 12 and not whole.retry
