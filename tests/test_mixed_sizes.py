"""`single_camera: false` gives every image size its own camera, through extraction and mapping."""

from __future__ import annotations

import cv2
import pycolmap
import pytest

from semval.sfm.features import FeatureOptions, build_database
from semval.sfm.ingest import ingest_folder
from semval.sfm.mapping import load_model, reconstruct

pytestmark = pytest.mark.slow


def test_mixed_image_sizes_register_all_with_one_camera_per_size(tiny_scene, tmp_path):
    source = tmp_path / "source"
    source.mkdir()
    names = sorted(p.name for p in (tiny_scene / "images").iterdir())
    for k, name in enumerate(names):  # every third image taken at a larger size
        image = cv2.imread(str(tiny_scene / "images" / name))
        if k % 3 == 1:
            image = cv2.resize(image, (400, 300), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(source / name), image)
    manifest = ingest_folder(source, tmp_path / "images", single_camera=False)
    assert sorted(set(zip(manifest.width, manifest.height))) == [(320, 240), (400, 300)]

    options = FeatureOptions.from_scene({"single_camera": False, "max_image_size": 400})
    build_database(tmp_path / "images", manifest.name.tolist(), tmp_path / "database.db", options, threads=2)
    with pycolmap.Database.open(str(tmp_path / "database.db")) as db:
        sizes = {(c.width, c.height) for c in db.read_all_cameras()}
        assert db.num_images() == len(names)
    assert sizes == {(320, 240), (400, 300)}

    result = reconstruct(tmp_path / "database.db", tmp_path / "images", tmp_path / "sparse", "incremental", 0,
                         threads=1)
    model = load_model(tmp_path / "sparse")
    assert result.status == "ok" and model.num_reg_images() == len(names)
    registered_sizes = {(model.cameras[im.camera_id].width, model.cameras[im.camera_id].height)
                        for im in model.images.values()}
    assert registered_sizes == {(320, 240), (400, 300)}
