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


def test_a_global_run_whose_seed_registers_nothing_retries_with_derived_seeds(tiny_database, tiny_scene, tmp_path,
                                                                             monkeypatch):
    """Global mapping hangs on its seed. Seed 0 is made to register nothing here (as it did on
    a real street video); the retry maps with seed 1000, keeps that model and says so."""
    from semval.sfm import mapping

    database, images = tiny_database, tiny_scene / "images"
    real_map = mapping._map
    seeds = []

    def seed_zero_fails(database, image_dir, folder, mapper, seed, opts, total):
        seeds.append(seed)
        if seed == 0:
            folder.mkdir()
            return [], "COLMAP global mapping raised: no images registered"
        return real_map(database, image_dir, folder, mapper, seed, opts, total)

    monkeypatch.setattr(mapping, "_map", seed_zero_fails)
    result = reconstruct(database, images, tmp_path / "sparse", "global", 0, threads=1)
    assert seeds == [0, 1000]  # the first derived seed registers enough: no third try
    assert result.status == "ok" and result.registered_images >= 10 and result.model_seed == 1000
    assert result.retry == (f"registered of 12 images by seed: seed 0: 0, seed 1000: {result.registered_images}; "
                            "the model is seed 1000's")
    # nothing registers under any seed: failed, with every seed's count
    monkeypatch.setattr(mapping, "_map", lambda database, image_dir, folder, mapper, seed, opts, total:
                        (seeds.append(seed), folder.mkdir(), ([], "no images registered"))[-1])
    seeds.clear()
    failed = reconstruct(database, images, tmp_path / "failed", "global", 3, threads=1)
    assert seeds == [3, 1003, 2003] and failed.status == "failed" and failed.model_seed == 3
    assert failed.retry.startswith("registered of 12 images by seed: seed 3: 0, seed 1003: 0, seed 2003: 0")
    off = reconstruct(database, images, tmp_path / "off", "global", 3, threads=1,
                      options=MappingOptions.from_config({"global_retry_seeds": 0}))
    assert off.status == "failed" and off.retry == "" and off.model_seed == 3
