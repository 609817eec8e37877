"""Unit tests of the fold verdict's pieces (no mapping)."""

import numpy as np
import pandas as pd
import pytest

from semval.registration.verdict import epipolar_agreement, robust_extent, verdict_scores


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_epipolar_agreement_true_pose_and_flipped_pose():
    rng = np.random.default_rng(0)
    X = rng.uniform([-3, -2, 6], [3, 2, 12], (200, 3))
    Ri, ti = np.eye(3), np.zeros(3)
    Rj, tj = _rot_z(5), np.array([-0.7, 0.0, 0.05])
    xi = X[:, :2] / X[:, 2:]
    Xj = X @ Rj.T + tj
    xj = Xj[:, :2] / Xj[:, 2:]
    assert epipolar_agreement(xi, xj, Ri, ti, Rj, tj, 500.0, 4.0) > 0.99
    # the same matches under a pose rotated 180 degrees about the vertical (a fold) disagree
    Rf = np.array([[-1, 0, 0], [0, 1, 0], [0, 0, -1]]) @ Rj
    assert epipolar_agreement(xi, xj, Ri, ti, Rf, np.array([0.0, 0.0, 8.0]), 500.0, 4.0) < 0.2


def test_robust_extent_ignores_a_camera_thrown_far_away():
    c = np.c_[np.cos(np.linspace(0, 6, 36)) * 4, np.sin(np.linspace(0, 6, 36)) * 4, np.zeros(36)]
    far = np.vstack([c, [[1e5, 0, 0]]])
    assert robust_extent(far) < 20


def test_verdict_scores_even_split_scores_best_tied_reference():
    img = pd.DataFrame({"registered": [True] * 4, "group": [0, 0, 1, 1],
                        "misregistered": [False, False, True, True],
                        "gt_misregistered": [True, True, False, False]})
    assert verdict_scores(img)["precision"] == 0.0
    assert verdict_scores(img, [0, 1])["precision"] == 1.0


def _mapped_scene(root, synthetic: dict, max_image_size: int, mapper: str = "incremental"):
    """Render a square, match it and map one seeded run: (scene folder, database, model folder)."""
    import pycolmap  # noqa: F401  (semval is imported first, above)

    from semval.sfm.features import FeatureOptions, build_database
    from semval.sfm.mapping import reconstruct, write_run_result
    from semval.synthetic.render import camera_prior, image_names, render_scene
    from semval.synthetic.scene import SyntheticOptions

    opts = SyntheticOptions.from_config(synthetic)
    render_scene(opts, root / "scene")
    database = root / "database.db"
    build_database(root / "scene" / "images", image_names(opts), database,
                   FeatureOptions.from_scene({"synthetic": {}, "max_image_size": max_image_size,
                                              "camera_params": camera_prior(opts, "SIMPLE_RADIAL")}), threads=2)
    result = reconstruct(database, root / "scene" / "images", root / "run" / "sparse", mapper, 0, threads=1)
    write_run_result(result, root / "run" / "reconstruction.json")
    return root / "scene", database, root / "run"


def _judge_and_repair(scene, database, run, tmp):
    import pycolmap

    from semval.evaluation.cameras import camera_errors
    from semval.registration.repair import repair_stage
    from semval.registration.verdict import RegistrationOptions, judge, write_verdict
    from semval.sfm.mapping import load_model

    options = RegistrationOptions.from_config()
    gt = pycolmap.Reconstruction(str(scene / "gt_sparse"))
    rec = load_model(run / "sparse")
    verdict = judge(database, rec, options, gt=gt, threshold_fraction=0.05)
    files = [tmp / "registration.parquet", tmp / "pairs.parquet", tmp / "registration.json"]
    write_verdict(verdict, *files)
    repaired = tmp / "repaired"
    result = repair_stage(database, scene / "images", run / "sparse", run / "reconstruction.json", *files,
                          repaired / "sparse", repaired / "reconstruction.json", repaired / "repair.parquet",
                          repaired / "database.db", 1, options)
    within = {name: camera_errors(load_model(path), gt, 0.05)[1]["fraction_within"]
              for name, path in (("raw", run / "sparse"), ("repaired", repaired / "sparse"))}
    return verdict, result, within, pd.read_parquet(repaired / "repair.parquet")


@pytest.mark.slow
def test_a_folded_square_is_judged_exactly_and_its_repaired_run_is_right(tmp_path):
    """A half-symmetric square (one pair of opposite facades copied, no distinguishing object,
    not the demo's seed): the incremental run folds; the verdict names exactly the folded
    images and the run re-mapped without the blamed pairs places every camera."""
    scene, database, run = _mapped_scene(
        tmp_path, {"num_images": 36, "duplicate_facades": "pair", "distinguishing_objects": 0, "seed": 5}, 640)
    verdict, result, within, removed = _judge_and_repair(scene, database, run, tmp_path)
    assert within["raw"] < 0.75, "the raw run was expected to fold"
    assert verdict.ordered and len(verdict.groups) >= 2
    sizes = verdict.images[verdict.images.registered].groupby("group").size()
    scores = verdict_scores(verdict.images, sorted(sizes[sizes == sizes.max()].index))
    assert scores["precision"] == 1.0 and scores["recall"] == 1.0 and scores["gt_misregistered"] > 10
    assert len(removed) > 0 and "removed" in result.repair and result.status == "ok"
    assert within["repaired"] >= 0.95


@pytest.mark.slow
def test_a_correct_model_gets_no_verdict_and_its_repaired_run_is_a_copy(tmp_path):
    from conftest import TINY_SYNTHETIC

    scene, database, run = _mapped_scene(tmp_path, TINY_SYNTHETIC, 320)
    verdict, result, within, removed = _judge_and_repair(scene, database, run, tmp_path)
    assert within["raw"] == 1.0 and len(verdict.groups) == 1
    assert not verdict.images["misregistered"].any() and (verdict.images["verdict"] == "ok").all()
    assert removed.empty and result.repair.startswith("nothing to repair")
    assert within["repaired"] == 1.0
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (run / "sparse" / name).read_bytes() == (tmp_path / "repaired" / "sparse" / name).read_bytes()
