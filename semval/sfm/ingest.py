"""Ingest a scene's source (image folder, video, or the synthetic square) into results/{scene}/images."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from semval import logger
from semval.io import InputError, atomic_directory, write_bytes

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
MANIFEST_COLUMNS = ("name", "width", "height", "sha1")


def _sha1(data: bytes) -> str:
    return hashlib.sha1(data).hexdigest()


def _check_name(name: str, source: Path) -> None:
    if "/" in name or "\\" in name or name.startswith(".") or name != name.strip():
        raise InputError(f"{source / name}: image name is not a plain file name; rename the file")


def ingest_folder(source: Path, out_dir: Path, single_camera: bool, on_corrupt: str = "fail") -> pd.DataFrame:
    """Copy every decodable image of ``source`` into ``out_dir`` and return the manifest.

    Corrupt images fail the scene or, with ``on_corrupt: skip``, are skipped with a warning
    that lists them. With a single camera all images must share one size.
    """
    source = Path(source)
    if not source.is_dir():
        raise InputError(f"{source}: image folder not found; fix the scene's `images:` path")
    files = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise InputError(f"{source}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder; "
                         "point `images:` at the folder holding them")
    rows, corrupt = [], []
    with atomic_directory(out_dir) as tmp:
        for path in files:
            _check_name(path.name, source)
            data = path.read_bytes()
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            if image is None or image.size == 0:
                corrupt.append(path.name)
                continue
            shutil.copyfile(path, tmp / path.name)
            rows.append((path.name, int(image.shape[1]), int(image.shape[0]), _sha1(data)))
        if corrupt and on_corrupt != "skip":
            raise InputError(f"{source / corrupt[0]}: cannot decode image ({len(corrupt)} corrupt in "
                             f"{source}); remove it or set the scene's `on_corrupt: skip`")
        if corrupt:
            logger.warning("skipped %d corrupt image(s) in %s: %s", len(corrupt), source, ", ".join(corrupt))
        if not rows:
            raise InputError(f"{source}: none of the images could be decoded; check the files")
        manifest = pd.DataFrame(rows, columns=MANIFEST_COLUMNS)
        _check_sizes(manifest, source, single_camera)
    return manifest


def _check_sizes(manifest: pd.DataFrame, source: Path, single_camera: bool) -> None:
    sizes = manifest.groupby(["width", "height"]).size()
    if single_camera and len(sizes) > 1:
        odd = manifest[(manifest.width != manifest.width.iloc[0]) | (manifest.height != manifest.height.iloc[0])]
        raise InputError(
            f"{source / odd.name.iloc[0]}: image size {odd.width.iloc[0]}x{odd.height.iloc[0]} differs "
            f"from {manifest.width.iloc[0]}x{manifest.height.iloc[0]} with one shared camera; resize the "
            "images or set the scene's `single_camera: false`")


def ingest_video(source: Path, out_dir: Path, fps: float | None, max_frames: int | None,
                 jpeg_quality: int = 95) -> pd.DataFrame:
    """Extract frames (every ``1/fps`` s, at most ``max_frames``), named by frame number."""
    source = Path(source)
    if not source.is_file():
        raise InputError(f"{source}: video not found; fix the scene's `video:` path")
    capture = cv2.VideoCapture(str(source))
    if not capture.isOpened():
        raise InputError(f"{source}: OpenCV cannot open the video; convert it (e.g. to H.264 MP4)")
    native = capture.get(cv2.CAP_PROP_FPS) or 0.0
    step = max(1, int(round(native / fps))) if fps and native > 0 else 1
    rows = []
    with atomic_directory(out_dir) as tmp:
        index = 0
        while max_frames is None or len(rows) < max_frames:
            ok, frame = capture.read()
            if not ok:
                break
            if index % step == 0:
                name = f"frame_{index:06d}.jpg"
                ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
                write_bytes(tmp / name, buf.tobytes())
                rows.append((name, int(frame.shape[1]), int(frame.shape[0]), _sha1(buf.tobytes())))
            index += 1
        capture.release()
        if not rows:
            raise InputError(f"{source}: no frame could be decoded; check or re-encode the video")
        if max_frames is not None and len(rows) < max_frames:
            logger.warning("%s gave %d frames, fewer than max_frames=%d", source, len(rows), max_frames)
    return pd.DataFrame(rows, columns=MANIFEST_COLUMNS)


def write_manifest(manifest: pd.DataFrame, path: Path) -> None:
    write_bytes(Path(path), manifest.to_csv(index=False).encode())


def video_frame_count(video: Path, fps: float | None, max_frames: int | None) -> int:
    """Frames ``ingest_video`` will take, from the container's frame count (0 if unreadable)."""
    capture = cv2.VideoCapture(str(video))
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0) if capture.isOpened() else 0
    native = capture.get(cv2.CAP_PROP_FPS) or 0.0
    capture.release()
    step = max(1, int(round(native / fps))) if fps and native > 0 else 1
    count = (total + step - 1) // step
    return min(count, max_frames) if max_frames else count


def image_count_hint(scene_cfg: dict) -> int:
    """Images a scene will have, known from config before ingest (for chunks and resources).

    Exact for synthetic scenes and image folders (less any corrupt image skipped); for a
    video, the container's frame count, which some formats only estimate.
    """
    if "synthetic" in scene_cfg:
        return int(scene_cfg["synthetic"].get("num_images", 36))
    if "video" in scene_cfg:
        return video_frame_count(Path(scene_cfg["video"]), scene_cfg.get("fps"), scene_cfg.get("max_frames"))
    folder = Path(scene_cfg.get("images", ""))
    if folder.is_dir():
        return sum(1 for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    return 0


def ingest_scene(scene: str, scene_cfg: dict, images_out: Path, manifest_path: Path,
                 synthetic_dir: Path | None = None) -> pd.DataFrame:
    """The ingest stage: one scene's source into ``images_out`` plus its manifest."""
    if "synthetic" in scene_cfg:
        if synthetic_dir is None:
            raise InputError(f"scenes.{scene}.synthetic: the rendered scene folder is missing")
        manifest = ingest_folder(Path(synthetic_dir) / "images", images_out, single_camera=True)
    elif "video" in scene_cfg:
        manifest = ingest_video(Path(scene_cfg["video"]), images_out, scene_cfg.get("fps"),
                                scene_cfg.get("max_frames"))
    elif "images" in scene_cfg:
        manifest = ingest_folder(Path(scene_cfg["images"]), images_out,
                                 single_camera=scene_cfg.get("single_camera", True),
                                 on_corrupt=scene_cfg.get("on_corrupt", "fail"))
    else:
        raise InputError(f"scenes.{scene}: give one source, `images:`, `video:` or `synthetic:`")
    write_manifest(manifest, manifest_path)
    logger.info("%s: %d images", scene, len(manifest))
    return manifest
