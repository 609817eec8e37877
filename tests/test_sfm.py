"""COLMAP stages on the tiny synthetic scene: a correct model, seeded determinism, failed runs."""

import numpy as np
import pycolmap
import pytest
from conftest import TINY_SYNTHETIC

from semval.evaluation.cameras import camera_errors
from semval.runs import run_id
from semval.sfm.features import FeatureOptions, build_database
from semval.sfm.mapping import load_model, reconstruct
from semval.statistics import statistics_row

pytestmark = pytest.mark.slow


def _row(model_dir, result):
    return statistics_row(load_model(model_dir), scene="tiny", run="r", mapper=result.mapper,
                          seed=result.seed, stage="raw", status=result.status)


def test_incremental_run_is_right_and_seeded_runs_are_identical(tiny_scene, tiny_database, tmp_path):
    first = reconstruct(tiny_database, tiny_scene / "images", tmp_path / "a", "incremental", 7, threads=1)
    second = reconstruct(tiny_database, tiny_scene / "images", tmp_path / "b", "incremental", 7, threads=1)
    assert first.status == "ok" and first.registered_images >= 10
    assert _row(tmp_path / "a", first) == _row(tmp_path / "b", second)
    gt = pycolmap.Reconstruction(str(tiny_scene / "gt_sparse"))
    _, summary = camera_errors(load_model(tmp_path / "a"), gt, 0.05)
    size = TINY_SYNTHETIC.get("size", 20.0)
    assert summary["median_centre_error"] < 0.01 * size, summary


def test_global_run_writes_a_model_and_is_seeded(tiny_scene, tiny_database, tmp_path):
    result = reconstruct(tiny_database, tiny_scene / "images", tmp_path / "g", "global", 0, threads=1)
    again = reconstruct(tiny_database, tiny_scene / "images", tmp_path / "h", "global", 0, threads=1)
    assert result.status == "ok" and result.registered_images >= 10
    assert load_model(tmp_path / "g").num_points3D() > 100
    assert _row(tmp_path / "g", result) == _row(tmp_path / "h", again)


def test_images_without_overlap_give_a_failed_run_not_a_crash(tmp_path):
    rng = np.random.default_rng(1)
    images = tmp_path / "noise"
    images.mkdir()
    import cv2

    for i in range(5):
        cv2.imwrite(str(images / f"n{i}.jpg"), rng.integers(0, 255, (120, 160, 3), np.uint8))
    db = tmp_path / "database.db"
    build_database(images, sorted(p.name for p in images.iterdir()), db, FeatureOptions.from_scene(), threads=1)
    for mapper in ("incremental", "global"):
        result = reconstruct(db, images, tmp_path / mapper, mapper, 0, threads=1)
        assert result.status == "failed" and result.reason
        assert load_model(tmp_path / mapper) is None
        assert _row(tmp_path / mapper, result)["registered_images"] == 0


def test_run_ids_and_unknown_mapper():
    assert run_id("incremental", 3) == "incremental-seed3"
    from semval.io import InputError

    with pytest.raises(InputError, match="unknown mapper"):
        reconstruct("x.db", ".", "out", "hierarchical", 0, 1)
