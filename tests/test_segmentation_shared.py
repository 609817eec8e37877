"""The real shared networks through the stage on a few CamVid frames (CPU)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from semval.classes import CITYSCAPES_ID
from semval.semantics.presets import PRESETS
from semval.semantics.stage import segment_chunk

SHARED = Path(__file__).resolve().parents[2] / "shared"
CAMVID = SHARED / "data" / "camvid-0016E5"
FRAMES = ("0016E5_07959", "0016E5_08159")
CAMVID_ROAD, CAMVID_IGNORE = 3, 11
# Cityscapes trainId -> CamVid id (../shared/README.md).
CITYSCAPES_TO_CAMVID = np.array([3, 4, 1, 1, 7, 2, 6, 6, 5, 5, 0, 9, 10, 8, 8, 8, 8, 10, 10])

pytestmark = [
    pytest.mark.shared,
    pytest.mark.skipif(not (SHARED / "models").is_dir() or not CAMVID.is_dir(),
                       reason=f"{SHARED} (real models and CamVid) is not present beside the project"),
]


@pytest.fixture(scope="module")
def camvid_labels(tmp_path_factory):
    """Labels of both presets for two frames, with the stage's default options."""
    out = tmp_path_factory.mktemp("camvid")
    images = [CAMVID / "images" / f"{stem}.png" for stem in FRAMES]
    tables = {}
    for preset in ("cityscapes", "ade20k"):
        tables[preset] = segment_chunk(images, out / preset, {"model": preset}, threads=2)
    labels = {(preset, stem): cv2.imread(str(out / preset / "labels" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
              for preset in tables for stem in FRAMES}
    return out, tables, labels


def band_share(labels: np.ndarray, rows: slice, class_ids: list[int]) -> float:
    return float(np.isin(labels[rows], class_ids).mean())


def test_cityscapes_preset_on_camvid(camvid_labels):
    out, tables, labels = camvid_labels
    sky_like = [CITYSCAPES_ID[n] for n in ("sky", "building", "vegetation")]
    for stem in FRAMES:
        predicted = labels["cityscapes", stem]
        assert predicted.shape == (360, 480)
        assert band_share(predicted, slice(0, 36), sky_like) > 0.9
        assert band_share(predicted, slice(-36, None), [CITYSCAPES_ID["road"]]) > 0.8
        truth = cv2.imread(str(CAMVID / "labels" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        valid = truth != CAMVID_IGNORE
        assert (CITYSCAPES_TO_CAMVID[predicted][valid] == truth[valid]).mean() > 0.8
        confidence = cv2.imread(str(out / "cityscapes" / "confidence" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert confidence.shape == (360, 480) and confidence.max() > 100
    table = tables["cityscapes"]
    assert set(table["image_name"]) == {f"{stem}.png" for stem in FRAMES}
    road = table[table["class_name"] == "road"]["fraction"]
    assert (road > 0.2).all()


def test_ade20k_preset_on_camvid(camvid_labels):
    out, _, labels = camvid_labels
    names = PRESETS["ade20k"].classes
    sky_like = [names.index(n) for n in ("sky", "building", "tree", "wall", "house", "plant")]
    for stem in FRAMES:
        predicted = labels["ade20k", stem]
        assert predicted.shape == (360, 480) and predicted.max() < len(names)
        assert band_share(predicted, slice(0, 36), sky_like) > 0.85
        assert band_share(predicted, slice(-36, None), [names.index("road")]) > 0.8
        assert not (out / "ade20k" / "confidence" / f"{stem}.png").exists()  # ids only: no scores

