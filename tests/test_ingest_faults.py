"""Ingest faults that gave silently wrong or confusing results later: images that OpenCV
(segmentation) and COLMAP (features) decode differently, empty files, names whose label
maps collide, and warnings that only reached the log file."""

import json
import struct
import subprocess
import sys

import cv2
import numpy as np
import pycolmap
import pytest

from semval.io import InputError
from semval.semantics.stage import read_image_rgb
from semval.sfm.features import FeatureOptions, build_database
from semval.sfm.ingest import ingest_folder

RNG = np.random.default_rng(0)
# smooth (JPEG re-encodes it almost losslessly) and with no symmetry (every orientation differs)
PIXELS = cv2.resize(RNG.integers(0, 255, (6, 8, 3), np.uint8), (64, 48), interpolation=cv2.INTER_CUBIC)
FOCAL_35MM = 28


def _exif(orientation: int, order: str) -> bytes:
    """A TIFF-structured EXIF block: IFD0 with the orientation, an Exif IFD with the 35 mm focal length."""
    head = (b"II" if order == "<" else b"MM") + struct.pack(order + "HI", 42, 8)
    sub_ifd = 8 + 2 + 2 * 12 + 4
    ifd0 = (struct.pack(order + "H", 2) + struct.pack(order + "HHIHH", 0x0112, 3, 1, orientation, 0)
            + struct.pack(order + "HHII", 0x8769, 4, 1, sub_ifd) + struct.pack(order + "I", 0))
    exif_ifd = struct.pack(order + "H", 1) + struct.pack(order + "HHIHH", 0xA405, 3, 1, FOCAL_35MM, 0)
    return head + ifd0 + exif_ifd + struct.pack(order + "I", 0)


def _jpeg_with_exif(orientation: int, order: str = "<") -> bytes:
    """A JPEG with a hand-made APP1 segment right after SOI, as cameras write it."""
    jpeg = cv2.imencode(".jpg", PIXELS, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    payload = b"Exif\x00\x00" + _exif(orientation, order)
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]


def _encoded(suffix: str, image: np.ndarray) -> bytes:
    return cv2.imencode(suffix, image)[1].tobytes()


ODD_IMAGES = {
    **{f"rotated_{o}.jpg": (lambda o=o: _jpeg_with_exif(o, "<" if o % 2 else ">")) for o in range(2, 9)},
    "alpha.png": lambda: _encoded(".png", np.dstack([PIXELS, np.arange(48 * 64).reshape(48, 64) % 256]).astype(np.uint8)),
    "deep.png": lambda: _encoded(".png", RNG.integers(0, 65535, (48, 64, 3), np.uint16)),
    "deep_grey.png": lambda: _encoded(".png", RNG.integers(0, 65535, (48, 64), np.uint16)),
    "float.tif": lambda: _encoded(".tif", RNG.random((48, 64, 3), np.float32)),
}
PLAIN_IMAGES = {
    "plain.jpg": lambda: _encoded(".jpg", PIXELS),
    "upright_exif.jpg": lambda: _jpeg_with_exif(1),
    "grey.png": lambda: _encoded(".png", PIXELS[..., 0]),
    "grey.jpg": lambda: _encoded(".jpg", PIXELS[..., 0]),
}


def _one_image_folder(tmp_path, name, make):
    src = tmp_path / "src"
    src.mkdir()
    (src / name).write_bytes(make())
    return src


@pytest.mark.parametrize("name", ODD_IMAGES)
def test_features_and_segmentation_read_one_image_of_the_manifest_size(tmp_path, name):
    src = _one_image_folder(tmp_path, name, ODD_IMAGES[name])
    manifest = ingest_folder(src, tmp_path / "out", single_camera=True)
    ingested = tmp_path / "out" / name
    colmap = pycolmap.Bitmap.read(str(ingested), True)
    opencv = read_image_rgb(ingested)
    size = (int(manifest.width[0]), int(manifest.height[0]))
    assert size == (colmap.width, colmap.height) == (opencv.shape[1], opencv.shape[0])
    assert colmap.exif_orientation() in (None, 1)
    stored = cv2.imread(str(ingested), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint8 and stored.shape == (size[1], size[0], 3), "8-bit BGR, no alpha"
    tolerance = 1 if name.endswith(".jpg") else 0  # two JPEG decoders may round the IDCT differently
    assert np.abs(colmap.to_array().astype(int) - opencv.astype(int)).max() <= tolerance


@pytest.mark.parametrize("name", [n for n in ODD_IMAGES if n.startswith("rotated")])
def test_rotated_jpeg_is_stored_upright_and_keeps_its_focal_length(tmp_path, name):
    src = _one_image_folder(tmp_path, name, ODD_IMAGES[name])
    ingest_folder(src, tmp_path / "out", single_camera=True)
    upright = cv2.imread(str(src / name), cv2.IMREAD_COLOR)  # OpenCV applies the orientation
    ingested = cv2.imread(str(tmp_path / "out" / name), cv2.IMREAD_COLOR)
    assert ingested.shape == upright.shape
    error = np.abs(ingested.astype(int) - upright.astype(int)).mean()
    assert error < 3, "one re-encode at quality 95 (any other orientation differs by about 70)"
    source_focal = pycolmap.Bitmap.read(str(src / name), True).exif_focal_length()
    assert source_focal is not None
    assert pycolmap.Bitmap.read(str(tmp_path / "out" / name), True).exif_focal_length() == pytest.approx(source_focal)


def test_the_features_stage_gives_the_camera_the_manifest_size(tmp_path):
    src = _one_image_folder(tmp_path, "portrait.jpg", lambda: _jpeg_with_exif(6))
    manifest = ingest_folder(src, tmp_path / "out", single_camera=True)
    build_database(tmp_path / "out", ["portrait.jpg"], tmp_path / "database.db", FeatureOptions.from_scene(), threads=1)
    with pycolmap.Database.open(str(tmp_path / "database.db")) as db:
        (camera,) = db.read_all_cameras()
    assert (camera.width, camera.height) == (manifest.width[0], manifest.height[0]) == (48, 64)


def test_deep_samples_are_scaled_to_8_bit_as_colmap_scales_them(tmp_path):
    deep = RNG.integers(0, 65535, (48, 64, 3), np.uint16)
    src = _one_image_folder(tmp_path, "deep.png", lambda: _encoded(".png", deep))
    ingest_folder(src, tmp_path / "out", single_camera=True)
    assert (cv2.imread(str(tmp_path / "out" / "deep.png"), cv2.IMREAD_UNCHANGED) == np.rint(deep / 257)).all()


def test_normalised_images_are_logged_with_the_reason(tmp_path, caplog):
    src = tmp_path / "src"
    src.mkdir()
    (src / "a.jpg").write_bytes(_jpeg_with_exif(6))
    (src / "b.png").write_bytes(ODD_IMAGES["alpha.png"]())
    (src / "c.jpg").write_bytes(PLAIN_IMAGES["plain.jpg"]())
    with caplog.at_level("INFO", logger="semval"):
        manifest = ingest_folder(src, tmp_path / "out", single_camera=False)
    assert manifest.set_index("name").loc["a.jpg", ["width", "height"]].tolist() == [48, 64]
    lines = [r.getMessage() for r in caplog.records if "normalised" in r.getMessage()]
    assert len(lines) == 2
    assert "a.jpg" in lines[0] and "EXIF orientation 6" in lines[0]
    assert "b.png" in lines[1] and "alpha" in lines[1]


@pytest.mark.parametrize("name", PLAIN_IMAGES)
def test_plain_images_are_copied_byte_for_byte(tmp_path, name):
    src = _one_image_folder(tmp_path, name, PLAIN_IMAGES[name])
    manifest = ingest_folder(src, tmp_path / "out", single_camera=True)
    assert (tmp_path / "out" / name).read_bytes() == (src / name).read_bytes()
    colmap = pycolmap.Bitmap.read(str(tmp_path / "out" / name), True)
    assert (manifest.width[0], manifest.height[0]) == (colmap.width, colmap.height) == (64, 48)


def test_empty_and_truncated_images_are_corrupt(tmp_path, caplog):
    src = tmp_path / "src"
    src.mkdir()
    (src / "good.jpg").write_bytes(PLAIN_IMAGES["plain.jpg"]())
    (src / "empty.jpg").write_bytes(b"")
    (src / "truncated.png").write_bytes(_encoded(".png", PIXELS)[:200])
    with pytest.raises(InputError, match=r"empty.jpg: cannot decode image.*on_corrupt: skip") as err:
        ingest_folder(src, tmp_path / "out", True)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()
    manifest = ingest_folder(src, tmp_path / "out", True, on_corrupt="skip")
    assert manifest.name.tolist() == ["good.jpg"]
    assert "empty.jpg" in caplog.text and "truncated.png" in caplog.text


@pytest.mark.parametrize("names", [("0005.jpg", "0005.png"), ("x.JPG", "x.jpg"), ("Door.png", "door.tif")])
def test_images_whose_label_maps_would_collide_are_rejected_before_any_write(tmp_path, names):
    src = tmp_path / "src"
    src.mkdir()
    for name in names:
        (src / name).write_bytes(_encoded(".png" if name.endswith("png") else ".jpg", PIXELS))
    with pytest.raises(InputError) as err:
        ingest_folder(src, tmp_path / "results" / "images", single_camera=True)
    message = str(err.value)
    assert all(name in message for name in names) and "rename" in message and "\n" not in message
    assert not (tmp_path / "results").exists()


def _semval_ingest(tmp_path, scene_cfg):
    """The ingest stage as the workflow runs it: its own process, output in a log file."""
    log = tmp_path / "ingest.log"
    out = subprocess.run([sys.executable, "-m", "semval", "--log", str(log), "ingest", "--scene", "s",
                          "--scene-config", json.dumps(scene_cfg), "--images", str(tmp_path / "images"),
                          "--manifest", str(tmp_path / "manifest.csv")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, log.read_text()[-2000:]
    return out.stderr, log.read_text()


def test_skipped_images_and_short_videos_are_reported_on_the_terminal(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "good.jpg").write_bytes(PLAIN_IMAGES["plain.jpg"]())
    (src / "empty.jpg").write_bytes(b"")
    terminal, log = _semval_ingest(tmp_path, {"images": str(src), "on_corrupt": "skip"})
    assert "empty.jpg" in log and "empty.jpg" in terminal
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for _ in range(3):
        writer.write(PIXELS)
    writer.release()
    terminal, log = _semval_ingest(tmp_path, {"video": str(video), "max_frames": 10})
    assert "fewer than max_frames" in log and "fewer than max_frames" in terminal
