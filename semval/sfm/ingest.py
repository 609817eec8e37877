"""Ingest a scene's source (image folder, video, or the synthetic square) into results/{scene}/images."""

from __future__ import annotations

import hashlib
import struct
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from semval import logger
from semval.config import block_defaults
from semval.io import InputError, atomic_directory, write_bytes

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
MANIFEST_COLUMNS = ("name", "width", "height", "sha1")
JPEG_QUALITY = 95
# The keys of a scene's block the ingest stage reads, by source (its rule passes only these).
SOURCE_KEYS = {"images": ("images", "on_corrupt", "single_camera"), "video": ("video", "fps", "max_frames"),
               "synthetic": ("synthetic",)}
ORIENTATION_TAG = 0x0112  # EXIF orientation, in the first directory (IFD0) of the TIFF structure


def _sha1(data: bytes) -> str:
    return hashlib.sha1(data).hexdigest()


def _check_name(name: str, source: Path) -> None:
    if "/" in name or "\\" in name or name.startswith(".") or name != name.strip():
        raise InputError(f"{source / name}: image name is not a plain file name; rename the file")


def _check_stems(files: list[Path]) -> None:
    """Label maps are named by image stem: two images of one stem would share one label map.
    Stems that differ only in letter case collide too, on case-insensitive disks."""
    seen: dict[str, Path] = {}
    for path in files:
        other = seen.setdefault(path.stem.casefold(), path)
        if other is not path:
            raise InputError(f"{other}: {path.name} has the same name but for the suffix or letter case, so "
                             "both would get one label map; rename one of them")


def folder_images(folder: Path) -> list[Path]:
    """The image files of ``folder`` (by suffix), sorted; none when it is no folder."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def _image_files(source: Path) -> list[Path]:
    """The folder's images, checked for what needs no decoding (so nothing is written on failure)."""
    if not source.is_dir():
        raise InputError(f"{source}: image folder not found; fix the scene's `images:` path")
    files = folder_images(source)
    if not files:
        raise InputError(f"{source}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder; "
                         "point `images:` at the folder holding them")
    for path in files:
        _check_name(path.name, source)
    _check_stems(files)
    return files


def ingest_folder(source: Path, out_dir: Path, single_camera: bool, on_corrupt: str = "fail") -> pd.DataFrame:
    """Copy every decodable image of ``source`` into ``out_dir`` and return the manifest.

    Images that OpenCV (segmentation) and COLMAP (features) could read differently are
    written normalised (see :func:`_ingest_image`), the others copied byte for byte.
    Corrupt images fail the scene or, with ``on_corrupt: skip``, are skipped with a warning
    that lists them. With a single camera all images must share one size.
    """
    source = Path(source)
    files = _image_files(source)
    rows, corrupt = [], []
    with atomic_directory(out_dir) as tmp:
        for path in files:
            ingested = _ingest_image(path)
            if ingested is None:
                corrupt.append(path.name)
                continue
            data, width, height = ingested
            (tmp / path.name).write_bytes(data)
            rows.append((path.name, width, height, _sha1(data)))
        if corrupt and on_corrupt != "skip":
            raise InputError(f"{source / corrupt[0]}: cannot decode image ({len(corrupt)} corrupt in "
                             f"{source}); remove it or set the scene's `on_corrupt: skip`")
        if corrupt:
            logger.warning("%s: skipped %d corrupt image(s) (on_corrupt: skip): %s", source, len(corrupt),
                           ", ".join(corrupt))
        if not rows:
            raise InputError(f"{source}: none of the images could be decoded; check the files")
        manifest = pd.DataFrame(rows, columns=MANIFEST_COLUMNS)
        _check_sizes(manifest, source, single_camera)
    return manifest


def _ingest_image(path: Path) -> tuple[bytes, int, int] | None:
    """The bytes to store for one image and its width and height; None if it cannot be decoded.

    OpenCV applies an EXIF orientation and COLMAP does not; they scale 16-bit samples
    differently and OpenCV's colour read refuses float ones. Such images are stored as
    OpenCV shows them (upright, alpha dropped) in plain 8-bit BGR, so every later stage
    reads the same pixels at the manifest's size.
    """
    data = path.read_bytes()
    decoded = _decode(data)
    if decoded is None:
        return None
    stored, exif = decoded
    reasons = _normalise_reasons(stored, exif)
    if not reasons:
        return data, int(stored.shape[1]), int(stored.shape[0])
    upright = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if upright is None:
        return None
    image = _to_bgr(_to_8bit(upright))
    logger.info("%s: normalised (%s): stored as 8-bit BGR, upright, without alpha", path, ", ".join(reasons))
    return _encode(image, exif, path), int(image.shape[1]), int(image.shape[0])


def _decode(data: bytes) -> tuple[np.ndarray, bytes | None] | None:
    """The stored pixels (orientation not applied, any depth and channels) and the EXIF block;
    None for bytes OpenCV cannot decode (empty, truncated, not an image)."""
    if not data:
        return None
    try:
        image, types, chunks = cv2.imdecodeWithMetadata(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error:
        return None
    if image is None or image.size == 0:
        return None
    exif = next((np.asarray(c).tobytes() for t, c in zip(types, chunks) if t == cv2.IMAGE_METADATA_EXIF), None)
    return image, exif


def _normalise_reasons(stored: np.ndarray, exif: bytes | None) -> list[str]:
    """Why the stages' readers could see this image differently (empty: they agree).

    Grey images are not on the list: both readers give them three equal channels.
    """
    reasons = []
    orientation = _exif_orientation(exif)
    if orientation not in (None, 1):
        reasons.append(f"EXIF orientation {orientation}")
    if stored.ndim == 3 and stored.shape[2] == 4:
        reasons.append("alpha channel")
    if stored.dtype != np.uint8:
        reasons.append(f"{stored.dtype} samples")
    return reasons


def _to_8bit(image: np.ndarray) -> np.ndarray:
    """8-bit samples as COLMAP scales them: integers from their type's range, floats from [0, 1]."""
    if image.dtype == np.uint8:
        return image
    top = np.iinfo(image.dtype).max if image.dtype.kind in "iu" else 1.0
    return np.rint(np.clip(image * np.float32(255.0 / top), 0, 255)).astype(np.uint8)


def _to_bgr(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 or image.shape[2] == 1 else image


def _encode(image: np.ndarray, exif: bytes | None, path: Path) -> bytes:
    """``image`` in the format of ``path``'s suffix. The EXIF block is kept, upright, because
    COLMAP takes its focal-length prior from it (formats without EXIF support drop it)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if path.suffix.lower() in (".jpg", ".jpeg") else []
    types, chunks = ([cv2.IMAGE_METADATA_EXIF], [np.frombuffer(_upright(exif), np.uint8)]) if exif else ([], [])
    ok, buf = cv2.imencodeWithMetadata(path.suffix, image, types, chunks, params)
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the normalised image")
    return buf.tobytes()


def _orientation_field(exif: bytes | None) -> tuple[str, int] | None:
    """Byte order and offset of the orientation value in IFD0 of a TIFF-structured EXIF block,
    where OpenCV reads it; None if the block has none (or is malformed)."""
    order = {b"II": "<", b"MM": ">"}.get(exif[:2]) if exif else None
    if order is None:
        return None
    try:
        ifd = struct.unpack_from(order + "I", exif, 4)[0]
        count = struct.unpack_from(order + "H", exif, ifd)[0]
        for entry in range(ifd + 2, ifd + 2 + 12 * count, 12):
            if struct.unpack_from(order + "H", exif, entry)[0] == ORIENTATION_TAG and entry + 10 <= len(exif):
                return order, entry + 8
    except struct.error:
        return None
    return None


def _exif_orientation(exif: bytes | None) -> int | None:
    field = _orientation_field(exif)
    return None if field is None else struct.unpack_from(field[0] + "H", exif, field[1])[0]


def _upright(exif: bytes) -> bytes:
    """``exif`` with orientation 1 (identity): the pixels it goes with are already upright."""
    field = _orientation_field(exif)
    if field is None:
        return exif
    order, offset = field
    return exif[:offset] + struct.pack(order + "H", 1) + exif[offset + 2:]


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
            logger.warning("%s: gave %d frames, fewer than max_frames=%d", source, len(rows), max_frames)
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
    return len(folder_images(Path(scene_cfg.get("images", ""))))


def source_keys(scene_cfg: dict) -> tuple[str, ...]:
    """The keys of ``scene_cfg`` its ingest reads: those of its one source."""
    return next(keys for source, keys in SOURCE_KEYS.items() if source in scene_cfg)


def ingest_scene(scene: str, scene_config: dict, images: Path, manifest: Path,
                 synthetic: Path | None = None) -> pd.DataFrame:
    """The ingest stage: one scene's source (its block ``scene_config``) into ``images`` plus
    its ``manifest``; ``synthetic``: the rendered scene of a synthetic one."""
    scene_cfg = block_defaults("scene", scene_config)
    if "synthetic" in scene_cfg:
        if synthetic is None:
            raise InputError(f"scenes.{scene}.synthetic: the rendered scene folder is missing")
        table = ingest_folder(Path(synthetic) / "images", images, single_camera=True)
    elif "video" in scene_cfg:
        table = ingest_video(Path(scene_cfg["video"]), images, scene_cfg.get("fps"), scene_cfg.get("max_frames"))
    elif "images" in scene_cfg:
        table = ingest_folder(Path(scene_cfg["images"]), images,
                              single_camera=scene_cfg["single_camera"], on_corrupt=scene_cfg["on_corrupt"])
    else:
        raise InputError(f"scenes.{scene}: give one source, `images:`, `video:` or `synthetic:`")
    write_manifest(table, manifest)
    logger.info("%s: %d images", scene, len(table))
    return table
