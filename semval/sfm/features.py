"""The features stage: SIFT features and matching of a scene into its COLMAP database."""
from __future__ import annotations

import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path

import pycolmap

from semval import logger
from semval.config import options_from_config
from semval.io import atomic_file, failed_write, write_text

# single_camera -> COLMAP's camera mode (AUTO: a new camera where the image size changes)
CAMERA_MODE = {True: pycolmap.CameraMode.SINGLE, False: pycolmap.CameraMode.AUTO}


@dataclass(frozen=True)
class FeatureOptions:
    """Per-scene feature and matching settings (config keys of a scene; defaults in the schema)."""

    camera_model: str
    max_image_size: int
    max_num_features: int
    matching: str  # exhaustive | sequential
    overlap: int  # sequential matching: neighbours per image
    camera_params: str  # known intrinsics in the camera model's order ("" = from EXIF/guess)
    single_camera: bool  # one camera for all images; false: a camera per image size

    @classmethod
    def from_scene(cls, scene_cfg: dict | None = None) -> FeatureOptions:
        """From a scene's block; keys it does not set take the schema's defaults."""
        return options_from_config(cls, "scene", scene_cfg)


def build_database(image_dir: Path, image_names: list[str], database: Path,
                   opts: FeatureOptions, threads: int) -> dict:
    """Extract SIFT features and match them; write ``database`` atomically.

    With ``single_camera`` all images share one camera (COLMAP drops an image of another
    size); without, COLMAP starts a new camera wherever the image size (or EXIF focal
    length) changes from the previous image, so every size has its own intrinsics.

    Matching is done once per scene and shared by every run of it. Extraction runs on one
    thread and two-view verification is seeded: measured here, multi-threaded CPU extraction
    gave different keypoints for the same images and unseeded RANSAC different inlier counts
    (3592-3616 on the tiny test scene), so two runs of one config gave different tables.
    Matching itself keeps ``threads`` (seeded, it gave identical databases).

    COLMAP aborts the process when a database write fails (a full disk), so the work runs in
    a child process: its death becomes one line naming the database, and the partial
    database is removed.
    """
    with (atomic_file(Path(database)) as tmp,
          ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("fork")) as pool):
        try:
            return pool.submit(_extract_and_match, tmp, image_dir, image_names, opts, threads).result()
        except BrokenProcessPool:
            raise failed_write(Path(database), tmp.parent, "COLMAP aborted writing the database") from None


def _extract_and_match(database: Path, image_dir: Path, image_names: list[str], opts: FeatureOptions,
                       threads: int) -> dict:
    started = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = opts.camera_model
    reader.camera_params = opts.camera_params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = opts.max_image_size
    extraction.num_threads = 1
    extraction.use_gpu = False
    extraction.sift.max_num_features = opts.max_num_features
    pycolmap.extract_features(database, image_dir, image_names=image_names,
                              camera_mode=CAMERA_MODE[opts.single_camera], reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    extracted = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    matching.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    if opts.matching == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = opts.overlap
        pairing.num_threads = threads
        pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(database, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    with pycolmap.Database.open(str(database)) as db:
        return {
            "images": int(db.num_images()),
            "keypoints": int(db.num_keypoints()),
            "matched_pairs": int(db.num_matched_image_pairs()),
            "verified_pairs": int(db.num_verified_image_pairs()),
            "inlier_matches": int(db.num_inlier_matches()),
            "extraction_seconds": round(extracted - started, 3),
            "matching_seconds": round(time.perf_counter() - extracted, 3),
        }


def features_stage(scene: str, scene_cfg: dict, image_dir: Path, manifest: Path, database: Path,
                   summary_path: Path, synthetic_dir: Path | None, threads: int) -> dict:
    """The features stage: the scene's matched database and a JSON summary of it."""
    from semval.io import read_manifest

    opts = FeatureOptions.from_scene(scene_cfg)
    if "synthetic" in scene_cfg and not opts.camera_params:
        from semval.synthetic.render import camera_prior
        from semval.synthetic.scene import SyntheticOptions

        synthetic = SyntheticOptions.from_config(scene_cfg["synthetic"])
        opts = replace(opts, camera_params=camera_prior(synthetic, opts.camera_model))
    names = read_manifest(manifest)["name"].tolist()
    summary = build_database(image_dir, names, database, opts, threads)
    summary["scene"] = scene
    write_text(Path(summary_path), json.dumps(summary, indent=2))
    logger.info("%s: %s", scene, summary)
    return summary
