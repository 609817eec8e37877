"""Ingest of image folders and videos: manifest, and one-line errors on bad input."""

import hashlib

import cv2
import numpy as np
import pytest

from semval.io import InputError, read_manifest
from semval.sfm.ingest import ingest_folder, ingest_scene, ingest_video


def _images(folder, n=3, size=(64, 48)):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(folder / f"img_{i}.jpg"), rng.integers(0, 255, (size[1], size[0], 3), np.uint8))
    return folder


def test_folder_manifest_has_sizes_and_sha1(tmp_path):
    src = _images(tmp_path / "src")
    manifest = ingest_folder(src, tmp_path / "out", single_camera=True)
    assert list(manifest.columns) == ["name", "width", "height", "sha1"]
    assert manifest.name.tolist() == ["img_0.jpg", "img_1.jpg", "img_2.jpg"]
    assert (manifest.width == 64).all() and (manifest.height == 48).all()
    assert manifest.sha1[0] == hashlib.sha1((src / "img_0.jpg").read_bytes()).hexdigest()
    assert (tmp_path / "out" / "img_2.jpg").read_bytes() == (src / "img_2.jpg").read_bytes()


def test_scene_ingest_writes_the_manifest(tmp_path):
    src = _images(tmp_path / "src", n=2)
    ingest_scene("s", {"images": str(src)}, tmp_path / "images", tmp_path / "manifest.csv")
    assert read_manifest(tmp_path / "manifest.csv").name.tolist() == ["img_0.jpg", "img_1.jpg"]


def test_missing_and_empty_folders_name_the_folder(tmp_path):
    with pytest.raises(InputError, match="missing_dir.*not found"):
        ingest_folder(tmp_path / "missing_dir", tmp_path / "out", True)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty: no images"):
        ingest_folder(tmp_path / "empty", tmp_path / "out", True)
    assert not (tmp_path / "out").exists()


def test_corrupt_image_fails_or_is_skipped_as_configured(tmp_path, caplog):
    src = _images(tmp_path / "src")
    (src / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    with pytest.raises(InputError, match="broken.jpg.*on_corrupt: skip"):
        ingest_folder(src, tmp_path / "out", True)
    assert not (tmp_path / "out").exists(), "a failed ingest leaves no partial output"
    manifest = ingest_folder(src, tmp_path / "out", True, on_corrupt="skip")
    assert "broken.jpg" not in manifest.name.tolist() and len(manifest) == 3
    assert "broken.jpg" in caplog.text


def test_mixed_sizes_with_one_camera_is_an_error(tmp_path):
    src = _images(tmp_path / "src", n=2)
    cv2.imwrite(str(src / "z_big.jpg"), np.zeros((100, 120, 3), np.uint8))
    with pytest.raises(InputError, match="z_big.jpg.*120x100.*single_camera: false"):
        ingest_folder(src, tmp_path / "out", single_camera=True)
    assert len(ingest_folder(src, tmp_path / "out", single_camera=False)) == 3


def _video(path, frames=20, fps=10.0):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48))
    for i in range(frames):
        frame = np.full((48, 64, 3), i * 10 % 255, np.uint8)
        writer.write(frame)
    writer.release()
    return path


def test_video_frames_by_fps_and_max_frames(tmp_path):
    video = _video(tmp_path / "clip.avi")
    manifest = ingest_video(video, tmp_path / "out", fps=5.0, max_frames=4)
    assert manifest.name.tolist() == ["frame_000000.jpg", "frame_000002.jpg", "frame_000004.jpg",
                                      "frame_000006.jpg"]
    assert (manifest.width == 64).all()


def test_short_video_warns_and_bad_video_fails(tmp_path, caplog):
    video = _video(tmp_path / "clip.avi", frames=3)
    manifest = ingest_video(video, tmp_path / "out", fps=None, max_frames=10)
    assert len(manifest) == 3 and "fewer than max_frames" in caplog.text
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"nope")
    with pytest.raises(InputError, match="bad.mp4"):
        ingest_video(bad, tmp_path / "out2", fps=None, max_frames=None)
    with pytest.raises(InputError, match="absent.mp4: video not found"):
        ingest_video(tmp_path / "absent.mp4", tmp_path / "out3", fps=None, max_frames=None)


def test_ingest_keeps_the_capture_times_of_copied_and_normalised_photos(tmp_path):
    """The capture order may rest on the EXIF times (semval.registration.order), which are
    read from the ingested images: a photo rotated upright by its EXIF orientation (written
    again) keeps its time as a copied one does."""
    from PIL import Image

    from semval.registration.order import capture_times

    source = tmp_path / "photos"
    source.mkdir()
    for name, orientation, stamp in (("b.jpg", 1, "2024:05:01 09:00:02"), ("a.jpg", 6, "2024:05:01 09:00:07")):
        exif = Image.Exif()
        exif[0x0112] = orientation
        exif.get_ifd(0x8769)[0x9003] = stamp
        exif.get_ifd(0x8769)[0x9291] = "40"
        Image.fromarray(np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(
            source / name, exif=exif.tobytes())
    ingest_folder(source, tmp_path / "images", single_camera=False)
    names = ["a.jpg", "b.jpg"]
    assert capture_times(tmp_path / "images", names) == capture_times(source, names)
    assert None not in capture_times(tmp_path / "images", names).values()
    assert Image.open(tmp_path / "images" / "a.jpg").size == (48, 64)  # written upright
