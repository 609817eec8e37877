"""Unit tests of the fold verdict's pieces (no mapping)."""

import json

import numpy as np
import pandas as pd
import pytest

from semval.registration.pairs import Pose, epipolar_agreement, normalised
from semval.registration.scores import gt_scores, verdict_scores
from semval.registration.sequence import ROBUST_PERCENTILE
from semval.scale import box_diagonal


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _pose(R, t):
    import pycolmap

    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.SIMPLE_PINHOLE, 500.0, 640, 480)
    return Pose(1, np.asarray(R, float), np.asarray(t, float), camera, np.zeros(0, np.int64))


def test_epipolar_agreement_true_pose_and_flipped_pose():
    rng = np.random.default_rng(0)
    X = rng.uniform([-3, -2, 6], [3, 2, 12], (200, 3))
    Ri, ti = np.eye(3), np.zeros(3)
    Rj, tj = _rot_z(5), np.array([-0.7, 0.0, 0.05])
    xi = X[:, :2] / X[:, 2:]
    Xj = X @ Rj.T + tj
    xj = Xj[:, :2] / Xj[:, 2:]
    assert epipolar_agreement(xi, xj, _pose(Ri, ti), _pose(Rj, tj), 4.0) > 0.99
    # the same matches under a pose rotated 180 degrees about the vertical (a fold) disagree
    Rf = np.array([[-1, 0, 0], [0, 1, 0], [0, 0, -1]]) @ Rj
    assert epipolar_agreement(xi, xj, _pose(Ri, ti), _pose(Rf, [0.0, 0.0, 8.0]), 4.0) < 0.2


def test_robust_extent_ignores_a_camera_thrown_far_away():
    c = np.c_[np.cos(np.linspace(0, 6, 36)) * 4, np.sin(np.linspace(0, 6, 36)) * 4, np.zeros(36)]
    far = np.vstack([c, [[1e5, 0, 0]]])
    assert box_diagonal(far, ROBUST_PERCENTILE) < 20


def test_verdict_scores_even_split_scores_best_tied_reference():
    img = pd.DataFrame({"registered": [True] * 4, "group": [0, 0, 1, 1],
                        "misregistered": [False, False, True, True],
                        "gt_misregistered": [True, True, False, False]})
    assert verdict_scores(img)["precision"] == 0.0
    assert verdict_scores(img, [0, 1])["precision"] == 1.0
    assert gt_scores(img)["precision"] == 1.0  # the two groups are of one size: a tie


def test_an_even_fold_whose_other_half_is_two_groups_is_scored_as_a_tie():
    """18 images in one group, the other 18 in two groups of 9 that GT places right: the verdict
    blames the 18 of its reference's complement; in an even split that is as right."""
    group = [1] * 18 + [0] * 9 + [2] * 9
    img = pd.DataFrame({"registered": True, "group": group, "misregistered": [g != 1 for g in group],
                        "gt_misregistered": [g == 1 for g in group]})
    scores = gt_scores(img)
    assert scores["precision"] == 1.0 and scores["recall"] == 1.0
    uneven = img.assign(misregistered=[g == 2 for g in group])
    assert gt_scores(uneven)["precision"] == 0.0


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


def _repair_files(database, images, run, verdict_files, order, repaired):
    from semval.registration.files import RepairFiles

    return RepairFiles.in_folders(run, repaired, tuple(verdict_files), database, images, order, threads=1)


def _judge_and_repair(scene, database, run, tmp, refine=True):
    import pycolmap

    from semval.evaluation.cameras import camera_errors
    from semval.registration.files import CaptureOrderFiles
    from semval.registration.order import CaptureOrder, capture_order_stage
    from semval.registration.refine import RepairOptions
    from semval.registration.repair import repair_stage
    from semval.registration.verdict import RegistrationOptions, judge, order_options, write_verdict
    from semval.sfm.mapping import MappingOptions, load_model

    options = RegistrationOptions.from_config()
    gt = pycolmap.Reconstruction(str(scene / "gt_sparse"))
    rec = load_model(run / "sparse")
    order = tmp / "capture_order.json"
    capture_order_stage(CaptureOrderFiles(scene="scene", source="synthetic", matching="exhaustive", order="auto",
                                          database=database, images=scene / "images", output=order), order_options(options))
    verdict = judge(database, rec, options, gt=gt, threshold_fraction=0.05, order=CaptureOrder.read(order))
    files = [tmp / "registration.parquet", tmp / "pairs.parquet", tmp / "registration.json"]
    write_verdict(verdict, *files)
    repaired = tmp / "repaired"
    result = repair_stage(_repair_files(database, scene / "images", run, files, order, repaired), options,
                          MappingOptions.from_config(), RepairOptions.from_config({"refine": refine}))
    within = {name: camera_errors(load_model(path), gt, 0.05)[1]["fraction_within"]
              for name, path in (("raw", run / "sparse"), ("repaired", repaired / "sparse"))}
    return verdict, result, within, pd.read_parquet(repaired / "repair.parquet")


@pytest.mark.slow
def test_a_folded_square_is_judged_exactly_and_its_repaired_run_is_right(tmp_path):
    """A half-symmetric square (one pair of opposite facades copied, no distinguishing object,
    not the demo's seed): the incremental run folds; the verdict names exactly the folded
    images, and the run refined without the blamed pairs places every camera, as does the
    run re-mapped without them."""
    from semval.registration.verdict import add_repair_moves
    from semval.sfm.mapping import load_model

    scene, database, run = _mapped_scene(
        tmp_path, {"num_images": 36, "duplicate_facades": "pair", "distinguishing_objects": 0, "seed": 5}, 640)
    verdict, result, within, removed = _judge_and_repair(scene, database, run, tmp_path)
    assert within["raw"] < 0.75, "the raw run was expected to fold"
    assert verdict.ordered and verdict.order == "names" and len(verdict.groups) >= 2
    scores = gt_scores(verdict.images)
    assert scores["precision"] == 1.0 and scores["recall"] == 1.0 and scores["gt_misregistered"] > 10
    assert len(removed) > 0 and "removed" in result.repair and result.status == "ok"
    assert result.repair_decision == "kept" and result.repair_path == "refined"
    assert within["repaired"] >= 0.95
    # the repaired run's table names the images the repair moved: exactly the folded ones
    moves = add_repair_moves(verdict.images, load_model(run / "sparse"), load_model(tmp_path / "repaired" / "sparse"),
                             verdict.images, 0.05)
    assert moves.moved_by_repair.tolist() == verdict.images.misregistered.tolist()
    # the repair before refinement, re-mapping from scratch, is there as the fallback
    (tmp_path / "remap").mkdir()
    _, remapped, within, _ = _judge_and_repair(scene, database, run, tmp_path / "remap", refine=False)
    assert remapped.repair_decision == "kept" and remapped.repair_path == "remapped"
    assert within["repaired"] >= 0.95


@pytest.mark.slow
def test_a_correct_model_gets_no_verdict_and_its_repaired_run_is_a_copy(tmp_path):
    from conftest import TINY_SYNTHETIC

    from semval.registration.verdict import add_repair_moves
    from semval.sfm.mapping import load_model

    scene, database, run = _mapped_scene(tmp_path, TINY_SYNTHETIC, 320)
    verdict, result, within, removed = _judge_and_repair(scene, database, run, tmp_path)
    assert within["raw"] == 1.0 and len(verdict.groups) == 1
    assert not verdict.images["misregistered"].any() and (verdict.images["verdict"] == "ok").all()
    assert removed.empty and result.repair.startswith("nothing to repair")
    assert within["repaired"] == 1.0
    moves = add_repair_moves(verdict.images, load_model(run / "sparse"), load_model(tmp_path / "repaired" / "sparse"),
                             verdict.images, 0.05)
    assert not moves.moved_by_repair.any() and moves.repair_shift.max() < 1e-9
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (run / "sparse" / name).read_bytes() == (tmp_path / "repaired" / "sparse" / name).read_bytes()


# ---------------------------------------------------------------------------- hand-built fold

RING, F_PX, W_PX, H_PX = 4.0, 200.0, 320, 240


def _ring_pose(i: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world rotation and camera centre of frame i of n on a ring, looking outward."""
    a = 2 * np.pi * i / n
    z = np.array([np.cos(a), np.sin(a), 0.0])
    x = np.cross(z, [0.0, 0.0, 1.0])
    y = np.cross(z, x)
    return np.stack([x, y, z]), np.array([RING * np.cos(a), RING * np.sin(a), 1.6])


def _hand_fold(tmp_path, folded: set[int], n: int = 16):
    """A database and a model of a ring of n frames in a 20 m square of walls; the frames in
    ``folded`` are placed, with every point they see, turned 180 degrees about the square's
    centre (how a doppelganger fold looks: internally consistent, wrong as a whole)."""
    import pycolmap

    rng = np.random.default_rng(0)
    s = np.linspace(-10, 10, 40)
    u, h = np.meshgrid(s, np.linspace(0.2, 8, 12))
    u, h = u.ravel() + rng.uniform(-0.2, 0.2, u.size), h.ravel()
    walls = [np.c_[u, np.full_like(u, side), h] for side in (-10, 10)]
    walls += [np.c_[np.full_like(u, side), u, h] for side in (-10, 10)]
    points = np.concatenate(walls)
    turn = np.diag([-1.0, -1.0, 1.0])  # 180 degrees about the vertical through the centre
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", F_PX, W_PX, H_PX)
    camera.params = [F_PX, F_PX, W_PX / 2, H_PX / 2]
    seen, keypoints = [], []
    for i in range(n):
        R, c = _ring_pose(i, n)
        cam = (points - c) @ R.T
        xy = F_PX * cam[:, :2] / cam[:, 2:] + [W_PX / 2, H_PX / 2]
        visible = np.flatnonzero((cam[:, 2] > 0.5) & (xy[:, 0] > 0) & (xy[:, 0] < W_PX)
                                 & (xy[:, 1] > 0) & (xy[:, 1] < H_PX))
        seen.append(visible)
        keypoints.append(xy[visible])
    database = tmp_path / "database.db"
    with pycolmap.Database.open(str(database)) as db:
        camera_id = db.write_camera(camera)
        for i in range(n):
            image_id = db.write_image(pycolmap.Image(name=f"frame_{i:04d}.jpg", camera_id=camera_id))
            kp = np.zeros((len(keypoints[i]), 6), np.float32)
            kp[:, :2], kp[:, 2], kp[:, 5] = keypoints[i], 1.0, 1.0
            db.write_keypoints(image_id, kp)
        for i in range(n):
            for j in range(i + 1, min(i + 3, n)):
                shared, a, b = np.intersect1d(seen[i], seen[j], return_indices=True)
                matches = np.stack([a, b], axis=1).astype(np.uint32)
                db.write_matches(i + 1, j + 1, matches)
                geometry = pycolmap.TwoViewGeometry()
                geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                geometry.inlier_matches = matches
                db.write_two_view_geometry(i + 1, j + 1, geometry)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    for i in range(n):
        R, c = _ring_pose(i, n)
        if i in folded:
            R, c = R @ turn.T, turn @ c
        image = pycolmap.Image(name=f"frame_{i:04d}.jpg", keypoints=keypoints[i].astype(np.float64),
                               camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))
    for group in (set(range(n)) - folded, folded):
        for k in range(len(points)):
            track = pycolmap.Track()
            for i in sorted(group):
                where = np.flatnonzero(seen[i] == k)
                if len(where):
                    track.add_element(i + 1, int(where[0]))
            if track.length() >= 2:
                rec.add_point3D(turn @ points[k] if group is folded else points[k], track)
    return database, rec


def _judge_hand(tmp_path, folded):
    from semval.registration.verdict import RegistrationOptions, judge

    database, rec = _hand_fold(tmp_path, folded)
    return judge(database, rec, RegistrationOptions.from_config())


def test_a_hand_built_fold_is_judged_exactly(tmp_path):
    folded = set(range(4, 10))
    verdict = _judge_hand(tmp_path, folded)
    table = verdict.images.set_index("image_name")
    assert verdict.ordered and len(verdict.groups) == 2
    called = {int(name[6:10]) for name in table.index[table.misregistered]}
    assert called == folded
    assert set(table.verdict) == {"ok", "misregistered"}
    # the junction pairs contradict the model, the pairs inside each side do not
    contradicted = {(int(a[6:10]), int(b[6:10])) for a, b in
                    verdict.pairs.loc[verdict.pairs.contradicted, ["image_name1", "image_name2"]].itertuples(index=False)}
    assert contradicted and all((i in folded) != (j in folded) for i, j in contradicted)
    assert table.loc["frame_0004.jpg", "sequence_score"] > 5  # 8 m jump against ~1.6 m steps


def test_a_hand_built_correct_ring_gets_no_verdict(tmp_path):
    verdict = _judge_hand(tmp_path, set())
    assert verdict.ordered and len(verdict.groups) == 1
    assert not verdict.images.misregistered.any() and (verdict.images.verdict == "ok").all()
    assert not verdict.pairs.contradicted.any()


def test_the_verdict_table_holds_each_camera_in_the_run_and_gt_frames(tmp_path):
    """The hand fold against its unfolded ring as GT, with frame 15 not registered: the
    alignment is the identity (the unfolded majority), the folded frames' aligned cameras are
    the turned ones, and registration.json keeps the alignment."""
    import json

    from semval.registration.verdict import RegistrationOptions, judge, read_verdict, write_verdict

    folded, n = set(range(4, 10)), 16
    database, rec = _hand_fold(tmp_path, folded, n)
    (tmp_path / "gt").mkdir()
    _, gt = _hand_fold(tmp_path / "gt", set(), n)
    rec.deregister_frame(rec.image(16).frame_id)
    verdict = judge(database, rec, RegistrationOptions.from_config(), gt=gt, threshold_fraction=0.05)
    table = verdict.images.set_index("image_name")
    xyz = ["x", "y", "z"]
    turn = np.diag([-1.0, -1.0, 1.0])
    truth = [_ring_pose(i, n) for i in range(n)]
    run_centres = np.array([turn @ c if i in folded else c for i, (_, c) in enumerate(truth)])
    run_views = np.array([(R @ turn.T)[2] if i in folded else R[2] for i, (R, _) in enumerate(truth)])
    registered = np.arange(n) != 15
    assert table["registered"].tolist() == registered.tolist()
    np.testing.assert_allclose(table[[f"centre_{a}" for a in xyz]].to_numpy()[registered], run_centres[registered], atol=1e-9)
    np.testing.assert_allclose(table[[f"view_{a}" for a in xyz]].to_numpy()[registered], run_views[registered], atol=1e-9)
    assert table.loc["frame_0015.jpg", ["centre_x", "view_x", "gt_aligned_x", "gt_centre_error"]].isna().all()
    # GT cameras for every image, the run's registered ones aligned into the GT frame (identity here)
    np.testing.assert_allclose(table[[f"gt_centre_{a}" for a in xyz]], [c for _, c in truth], atol=1e-9)
    np.testing.assert_allclose(table[[f"gt_view_{a}" for a in xyz]], [R[2] for R, _ in truth], atol=1e-9)
    np.testing.assert_allclose(table[[f"gt_aligned_{a}" for a in xyz]].to_numpy()[registered],
                               run_centres[registered], atol=1e-6)
    np.testing.assert_allclose(table[[f"gt_aligned_view_{a}" for a in xyz]].to_numpy()[registered],
                               run_views[registered], atol=1e-6)
    off = table.index.isin([f"frame_{i:04d}.jpg" for i in folded])
    np.testing.assert_allclose(table.loc[off, "gt_centre_error"], 2 * RING, atol=1e-6)
    assert table.loc[off, "gt_misregistered"].all() and not table.loc[~off, "gt_misregistered"].any()
    alignment = verdict.gt_alignment
    assert alignment.inliers == 9 and alignment.scale == pytest.approx(1.0)
    np.testing.assert_allclose(alignment.rotation, np.eye(3), atol=1e-9)
    files = [tmp_path / "registration.parquet", tmp_path / "pairs.parquet", tmp_path / "registration.json"]
    write_verdict(verdict, *files)
    record = json.loads(files[2].read_text())["gt_alignment"]
    assert set(record) == {"scale", "rotation", "translation", "inliers", "threshold"}
    assert record["threshold"] == pytest.approx(0.05 * np.linalg.norm(np.ptp([c for _, c in truth], axis=0)))
    again = read_verdict(*files).gt_alignment
    np.testing.assert_allclose(again.apply(run_centres), alignment.apply(run_centres))
    # without GT: no alignment, null in the file
    write_verdict(judge(database, rec, RegistrationOptions.from_config()), *files)
    assert json.loads(files[2].read_text())["gt_alignment"] is None
    assert read_verdict(*files).gt_alignment is None


def test_the_folded_group_gets_the_fold_back_as_its_correction(tmp_path):
    """The hand fold's folded frames were turned 180 degrees about the square's vertical axis:
    their group's correction (into the reference frame) is that turn."""
    from semval.registration.verdict import RegistrationOptions, judge

    folded = set(range(4, 10))
    verdict = judge(*_hand_fold(tmp_path, folded), RegistrationOptions.from_config())
    (other,) = [d for g, d in verdict.groups.items() if g != verdict.reference]
    assert {int(n[6:10]) for n in other["images"]} == folded
    turn = np.eye(4)
    turn[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(other["correction"], turn, atol=1e-3)


def test_the_refinement_puts_a_hand_built_fold_back_on_its_ring_and_registers_the_rest(tmp_path):
    """The hand fold refined under the verdict's corrections: every camera back on the ring
    (the unfolded ring as GT), the points made again from the matches (exact keypoints:
    reprojected within a hundredth of a pixel), and frame 15, which
    the raw run left unregistered, registered by the mapper continuing from the refined model."""
    from semval.evaluation.cameras import camera_errors
    from semval.registration.order import CaptureOrder
    from semval.registration.refine import RepairOptions, refine
    from semval.registration.repair import corrected_poses, sequence_neighbours
    from semval.registration.verdict import RegistrationOptions, judge

    database, rec = _hand_fold(tmp_path, set(range(4, 10)))
    (tmp_path / "gt").mkdir()
    _, gt = _hand_fold(tmp_path / "gt", set())
    rec.deregister_frame(rec.image(16).frame_id)
    options = RegistrationOptions.from_config()
    verdict = judge(database, rec, options)
    assert len(verdict.groups) == 2
    in_names = CaptureOrder(verdict.order, sequence=sorted(verdict.images["image_name"]))
    refined, used = refine(rec, corrected_poses(rec, verdict, 2.0), database, tmp_path, tmp_path,
                           lambda pairs: pytest.fail("no pair is contradicted once the fold is undone"),
                           sequence_neighbours(verdict, in_names, options), 0, 1, options, RepairOptions.from_config())
    assert used == database and refined.refuted.empty and refined.added == 1
    assert camera_errors(rec, gt, 0.05)[1]["fraction_within"] < 0.7
    errors = camera_errors(refined.model, gt, 0.05)[1]
    assert errors["images"] == 16 and errors["max_centre_error"] < 1e-3 and errors["max_rotation_error_deg"] < 0.05
    assert refined.model.num_points3D() > 300 and refined.model.compute_mean_reprojection_error() < 0.01


def test_an_image_the_repair_left_without_pairs_keeps_the_refined_model_consistent(tmp_path):
    """The repair may remove every verified pair of an image (a synthetic square's shuffled
    global run lost all of one image's). Its keypoints must still be loaded with the rest, or
    the model holds an image without them, bundle adjustment rejects the model as
    inconsistent and the repair stage fails."""
    from semval.registration.pairs import model_poses
    from semval.registration.refine import corrected_model, triangulated
    from semval.registration.repair import edit_database
    from semval.sfm.mapping import incremental_options

    database, rec = _hand_fold(tmp_path, set())
    lonely = [(i, j) for i in range(1, 17) for j in range(i + 1, 17) if 16 in (i, j)]
    edited = tmp_path / "edited.db"
    edit_database(database, edited, pd.DataFrame(lonely, columns=["image_id1", "image_id2"]), lambda copy: [], 1)
    model = corrected_model(rec, model_poses(rec))
    triangulated(model, edited, incremental_options(0, 1)).end_reconstruction(False)
    assert model.is_valid()
    assert model.num_points3D() > 0 and model.image(16).num_points3D == 0


def _hand_fold_repair(tmp_path, monkeypatch, ordered: bool, refined_model):
    """The hand fold as a finished run with its verdict, for the repair stage: one pair of
    neighbours blamed in place of a doppelganger pair (the hand fold has none), and the
    refinement replaced by ``refined_model(raw model)``. Returns the stage's result, the run and
    repaired folders and the verdict."""
    from dataclasses import replace

    from semval.registration import repair
    from semval.registration.order import CaptureOrder
    from semval.registration.refine import Refinement, RepairOptions
    from semval.registration.verdict import RegistrationOptions, judge, write_verdict
    from semval.sfm.mapping import MappingOptions, RunResult, write_run_result

    database, rec = _hand_fold(tmp_path, set(range(4, 10)))
    options = replace(RegistrationOptions.from_config(), order_free=not ordered)
    run, out, images = tmp_path / "run", tmp_path / "repaired", tmp_path / "images"
    images.mkdir()
    (run / "sparse").mkdir(parents=True)
    rec.write(str(run / "sparse"))
    write_run_result(RunResult(mapper="incremental", seed=0, status="ok", registered_images=16),
                     run / "reconstruction.json")
    order = tmp_path / "capture_order.json"
    order.write_text(json.dumps({"order": "names", "sequence": [f"frame_{i:04d}.jpg" for i in range(16)]} if ordered
                                else {"order": "none"}))
    files = [tmp_path / "registration.parquet", tmp_path / "pairs.parquet", tmp_path / "registration.json"]
    verdict = judge(database, rec, options, order=CaptureOrder.read(order))
    write_verdict(verdict, *files)
    blamed = pd.DataFrame([(1, 3, "frame_0000.jpg", "frame_0002.jpg", 100, 1.0, 0.0, True, "stand-in")],
                          columns=list(repair.REPAIR_COLUMNS))
    monkeypatch.setattr(repair, "blamed_pairs", lambda *args: blamed)
    monkeypatch.setattr(repair, "refine", lambda rec, *args, **kwargs: (
        Refinement(refined_model(rec), pd.DataFrame(), 0), args[1]))
    result = repair.repair_stage(_repair_files(database, images, run, files, order, out), options,
                                 MappingOptions.from_config(), RepairOptions.from_config())
    return result, run, out, verdict


@pytest.mark.parametrize("ordered", [True, False])
def test_a_refined_model_no_better_than_the_raw_one_falls_back_to_a_re_mapping(tmp_path, monkeypatch, ordered):
    """Where the refinement gives nothing better (here: the raw fold back), the repair maps
    the run again from scratch; the hand fold's outward ring, matched to two neighbours only,
    does not map from scratch (5 of 16 images), so that is rejected too: the raw model is
    copied, and reconstruction.json and repair.parquet say which paths were tried. Without
    capture order (judged on the spanning forest) nothing would tell a re-mapping that folded
    again from a repaired run, so none is tried."""
    import pycolmap

    from semval.sfm.mapping import read_run_result

    result, run, out, verdict = _hand_fold_repair(tmp_path, monkeypatch, ordered, pycolmap.Reconstruction)
    assert len(verdict.groups) == 2
    assert result.repair_decision == "rejected" and result.repair_path == "none"
    # The refinement without loop pairs failed, so it was made again with the one loop pair matched.
    assert "refined: the groups moved by their corrections (no loop pairs matched)" in result.repair
    assert "refined: the groups moved by their corrections (1 loop pairs matched)" in result.repair
    assert ("remapped: re-mapped" in result.repair) == ordered
    assert result.repair.count("not better") == (3 if ordered else 2)
    assert read_run_result(out / "reconstruction.json").repair.startswith("repair rejected")
    assert set(pd.read_parquet(out / "repair.parquet")["repair_path"]) == {"none"}
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (run / "sparse" / name).read_bytes() == (out / "sparse" / name).read_bytes()


def test_a_refinement_that_passes_without_loop_pairs_matches_none(tmp_path, monkeypatch):
    """The loop pairs (here: the ring's first and last frames, never matched) are matched only
    where the refinement without them fails: a refined model the check keeps, with nothing
    suspected, is the repair, and no pair is matched for it."""
    from semval.registration import repair

    (tmp_path / "truth").mkdir()
    _, truth = _hand_fold(tmp_path / "truth", set())

    def no_matching(*args):
        raise AssertionError("loop pairs matched")
    monkeypatch.setattr(repair, "match_listed_pairs", no_matching)
    result, _, _, _ = _hand_fold_repair(tmp_path, monkeypatch, True, lambda rec: truth)
    assert result.repair_decision == "kept" and result.repair_path == "refined"
    assert "(no loop pairs matched)" in result.repair and "1 loop pairs the corrected model places together listed" \
        in result.repair


def test_segments_either_side_of_a_lone_wrong_frame_join_but_not_across_a_fold():
    """Direct joins of segments whose neighbour pairs the model places right: across a lone
    wrong frame (segment 1, contradicted by both sides) yes; across a fold, no: on a street
    folded by one repeat, frames 0-7 (segment 0) agree with 10-17 (segment 2) through a
    doppelganger pair, while frame 8 (segment 1) agrees with 10-17 and contradicts 0-7."""
    from semval.registration.verdict import direct_joins

    lone_frame = {(0, 1): [0, 1500], (1, 2): [0, 900], (0, 2): [600, 0]}
    assert direct_joins(lone_frame) == [(0, 2)]
    fold = {(0, 1): [0, 1521], (0, 2): [441, 0], (1, 2): [1005, 0], (2, 3): [324, 1840]}
    assert direct_joins(fold) == []
    assert direct_joins({}) == []


def test_scale_and_translation_under_a_fixed_rotation_ignore_outliers():
    from semval.registration.sequence import _fit_scale_translation

    rng = np.random.default_rng(1)
    src = rng.uniform(-5, 5, (60, 3))
    rotation = _rot_z(170)
    tgt = 1.05 * src @ rotation.T + [2.0, -1.0, 0.5] + rng.normal(0, 0.005, (60, 3))
    tgt[:15] += rng.uniform(-5, 5, (15, 3))  # a quarter of the correspondences wrong
    T = _fit_scale_translation(src, tgt, rotation, thr=0.05, min_inliers=8)
    np.testing.assert_allclose(T[:3, :3], 1.05 * rotation, atol=2e-3)
    np.testing.assert_allclose(T[:3, 3], [2.0, -1.0, 0.5], atol=2e-2)
    assert _fit_scale_translation(src[:5], tgt[:5], rotation, thr=0.05, min_inliers=8) is None


def test_each_pose_holds_the_3d_point_of_every_keypoint_and_none_where_it_has_none(tmp_path):
    """model_poses visits only the keypoints with a 3D point; the ids it gives must be those
    read keypoint by keypoint, -1 for the rest."""
    from semval.registration.pairs import model_poses

    _, rec = _hand_fold(tmp_path, set(range(4, 10)))
    poses = model_poses(rec)
    assert len(poses) == rec.num_reg_images()
    for pose in poses.values():
        points = rec.image(pose.image_id).points2D
        expected = [p.point3D_id if p.has_point3D() else -1 for p in points]
        assert pose.point3D_ids.tolist() == expected
        assert 0 < (pose.point3D_ids >= 0).sum() < len(points)


def test_the_straddling_matches_reproject_under_the_true_correction_and_not_a_turned_one(tmp_path):
    """The support that picks a junction's correction among the candidates: under the fold's
    true correction the matches of the pairs straddling a junction reproject; under it turned
    a further 2 degrees about the vertical through the junction's last unfolded frame (a turn
    the epipolar test cannot see on this sideways walk) they do not."""
    from semval.registration.pairs import gather_evidence
    from semval.registration.sequence import _window_support
    from semval.registration.verdict import RegistrationOptions

    folded = set(range(4, 10))
    database, rec = _hand_fold(tmp_path, folded)
    opts = RegistrationOptions.from_config()
    ev = gather_evidence(database, rec, opts)
    poses = ev.poses
    seg_of = {f"frame_{i:04d}.jpg": int(i in folded) for i in range(16)}
    window = [(4, 5), (4, 6), (3, 5)]  # image ids (frame + 1): frames 2, 3 unfolded, 4, 5 folded
    true = np.eye(4)
    true[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    junction = poses["frame_0003.jpg"].centre
    turned = np.eye(4)
    turned[:3, :3] = _rot_z(2)
    turned[:3, 3] = junction - _rot_z(2) @ junction
    support = [_window_support(T, ev, window, seg_of, 0, opts) for T in (true, turned @ true)]
    assert support[0] > 0.99 and support[1] < 0.2


def test_the_repair_pairs_a_walks_passes_of_one_place_and_nothing_already_matched(tmp_path):
    """A ring walked twice, matched in capture order only (each frame with its next two): the
    pairs the repair adds are the two passes of each place, never a pair the database has."""
    from dataclasses import replace

    import pycolmap

    from semval.registration.repair import loop_pairs
    from semval.registration.verdict import RegistrationOptions

    n = 12
    rng = np.random.default_rng(0)
    poses = {}
    for k in range(2 * n):
        R, c = _ring_pose(k % n, n)
        centre = c + rng.normal(0, 0.05, 3)
        poses[f"frame_{k:04d}.jpg"] = Pose(k + 1, R, -R @ centre, None, np.zeros(0, np.int64))
    database = tmp_path / "database.db"
    with pycolmap.Database.open(str(database)) as db:
        camera_id = db.write_camera(pycolmap.Camera.create_from_model_name(1, "PINHOLE", F_PX, W_PX, H_PX))
        for name in poses:
            image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
            db.write_keypoints(image_id, np.c_[rng.uniform(0, W_PX, (50, 2)), np.ones((50, 1)),
                                               np.zeros((50, 2)), np.ones((50, 1))].astype(np.float32))
        matched = {(i, j) for i in range(2 * n) for j in (i + 1, i + 2) if j < 2 * n}
        for i, j in sorted(matched):
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geometry.inlier_matches = np.repeat(np.arange(40, dtype=np.uint32)[:, None], 2, axis=1)
            db.write_matches(i + 1, j + 1, geometry.inlier_matches)
            db.write_two_view_geometry(i + 1, j + 1, geometry)
    verified = pd.DataFrame([(f"frame_{i:04d}.jpg", f"frame_{j:04d}.jpg", 40) for i, j in sorted(matched)],
                            columns=["image_name1", "image_name2", "inliers"])
    opts = RegistrationOptions.from_config()
    pairs = {(int(a[6:10]), int(b[6:10])) for a, b in loop_pairs(database, poses, verified, opts)}
    assert {(k, k + n) for k in range(n)} <= pairs  # every place's two passes
    assert not pairs & matched and all(j - i >= n - 2 for i, j in pairs)  # only between passes
    nearest = {(int(a[6:10]), int(b[6:10]))
               for a, b in loop_pairs(database, poses, verified, replace(opts, loop_pairs_per_image=1))}
    assert nearest == {(k, k + n) for k in range(n)}
    assert loop_pairs(database, poses, verified, replace(opts, loop_pairs_per_image=0)) == []


def test_a_repaired_run_is_kept_only_when_the_verdict_trusts_more_of_it():
    from semval.registration.repair import RunEvidence, repair_verdict

    folded = RunEvidence(registered=36, suspected=17, contradicted_inliers=4000)
    assert repair_verdict(folded, RunEvidence(36, 0, 120)) == ""
    # fewer images registered than the raw run trusted, or still as folded: rejected
    assert "trusts 15 images" in repair_verdict(folded, RunEvidence(15, 0, 0))
    assert "trusts 19 images" in repair_verdict(folded, RunEvidence(36, 17, 0))
    # more images trusted, yet more of the kept pairs contradicted: rejected
    assert "contradicts 5000 inliers" in repair_verdict(folded, RunEvidence(36, 0, 5000))
    # without capture order the kept pairs are the repair's choice: conflicting views (measured
    # on the models alone) must become fewer too
    unordered = RunEvidence(36, 17, 4000, conflicting=10)
    assert repair_verdict(unordered, RunEvidence(36, 0, 120, conflicting=2)) == ""
    assert "holds 25 conflicting image pairs" in repair_verdict(unordered, RunEvidence(36, 0, 120, conflicting=25))
    assert "holds 10 conflicting image pairs" in repair_verdict(unordered, RunEvidence(36, 0, 120, conflicting=10))


def test_a_slide_along_a_sideways_walk_passes_the_epipolar_test_and_fails_transfer():
    """Cameras that walk sideways past a wall: the model puts the second camera 1.5 m further
    along the walk than it was. Its epipolar lines do not move (the baseline keeps its
    direction), so the Sampson test passes; the first camera's points, projected into it, land
    75 px off their keypoints, so the transfer test fails."""
    from semval.registration.pairs import transfer_errors

    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-3, 4, 150), rng.uniform(-2, 2, 150), np.full(150, 10.0)]
    a, b = _pose(np.eye(3), [0.0, 0.0, 0.0]), _pose(np.eye(3), [-0.5, 0.0, 0.0])
    slid = _pose(np.eye(3), [-2.0, 0.0, 0.0])
    kp_a, kp_b = a.project(X), b.project(X)
    a = Pose(a.image_id, a.R, a.t, a.camera, np.arange(150))  # keypoint k of a observes point k
    b, slid = (Pose(p.image_id, p.R, p.t, p.camera, np.full(150, -1)) for p in (b, slid))  # b observes none
    match = np.repeat(np.arange(150)[:, None], 2, axis=1)
    points = (np.arange(150), X)
    norm_a, norm_b = normalised(a.camera, kp_a), normalised(b.camera, kp_b)
    assert epipolar_agreement(norm_a, norm_b, a, b, 4.0) > 0.99
    assert epipolar_agreement(norm_a, norm_b, a, slid, 4.0) > 0.99
    to_first = np.zeros(150, int)  # every match's target: the one pose listed
    seen = a.point3D_ids[match[:, 0]]  # a's points, projected into b (or slid)
    assert (transfer_errors(seen, to_first, kp_b[match[:, 1]], [b], points) < 4.0).all()
    assert (transfer_errors(seen, to_first, kp_b[match[:, 1]], [slid], points) > 4.0).all()


@pytest.mark.parametrize("folded", [set(range(4, 10)), set()])
def test_without_capture_order_the_spanning_tree_finds_the_hand_built_fold(tmp_path, folded):
    """The same ring judged as a photo collection (order none): the maximum spanning tree of
    the strong pairs stands in for the sequence (registration.order_free, the default); the
    fold is found exactly, a correct ring gets one group, and with order_free off there is no
    verdict at all."""
    from dataclasses import replace

    from semval.registration.order import CaptureOrder
    from semval.registration.verdict import RegistrationOptions, judge

    database, rec = _hand_fold(tmp_path, folded)
    options = RegistrationOptions.from_config()
    verdict = judge(database, rec, options, order=CaptureOrder("none"))
    table = verdict.images.set_index("image_name")
    assert not verdict.ordered and verdict.order == "none"
    assert {int(name[6:10]) for name in table.index[table.misregistered]} == folded
    assert len(verdict.groups) == (2 if folded else 1)
    off = judge(database, rec, replace(options, order_free=False), order=CaptureOrder("none"))
    assert len(off.groups) == 1 and not off.images.misregistered.any()


def test_one_wrong_frame_in_a_correct_ring_is_the_only_one_blamed(tmp_path):
    """A lone frame placed wrong cuts the sequence twice; the segments before and after it are
    joined directly by the neighbour pair between them that the model places right (18
    inliers: the hand-built ring's frames two apart, hence min_inliers 15), so only the
    wrong frame is suspected, with and without capture order."""
    from dataclasses import replace

    from semval.registration.order import CaptureOrder
    from semval.registration.verdict import RegistrationOptions, judge

    database, rec = _hand_fold(tmp_path, {5})
    options = replace(RegistrationOptions.from_config(), min_inliers=15, order_free=True)
    for order in (None, CaptureOrder("none")):
        verdict = judge(database, rec, options, order=order)
        table = verdict.images.set_index("image_name")
        assert {int(name[6:10]) for name in table.index[table.misregistered]} == {5}


@pytest.mark.parametrize("junction_shift, groups", [(0.0, [[0, 1, 2, 3, 4, 6, 7, 8, 9, 10], [5]]),
                                                    (14.0, [[0, 1, 2, 3, 4], [5], [6, 7, 8, 9, 10]])])
def test_a_direct_join_holds_only_where_the_junctions_own_correction_keeps_the_segments_in_place(
        monkeypatch, junction_shift, groups):
    """A street walked sideways, frame 5 thrown away (contradicted by both sides), and the pair
    4-6 placed right by the model. Across a lone wrong frame the segments either side agree,
    and the correction their straddling matches give leaves them in place: one group. On a
    street folded by one repeat, frames 6-10 are laid one repeat (14 m) back over 0-4 and the
    doppelganger pair 4-6 is placed right as well, but the matches straddling the junction
    move 6-10 a repeat along the street: two groups, not one."""
    from types import SimpleNamespace

    from semval.registration import verdict

    names = [f"frame_{i:04d}.jpg" for i in range(11)]
    centres = {n: np.array([1.4 * i, 0.0, 0.0]) for i, n in enumerate(names)}
    centres[names[5]] = np.array([300.0, 80.0, 0.0])
    if junction_shift:
        centres.update({n: centres[n] - [junction_shift, 0.0, 0.0] for n in names[6:]})
    pairs = [(4, 5, True), (5, 6, True), (3, 5, True), (5, 7, True), (4, 6, False), (3, 6, False)]
    table = pd.DataFrame([(names[i], names[j], 400, c) for i, j, c in pairs],
                         columns=["image_name1", "image_name2", "inliers", "contradicted"])
    ev = SimpleNamespace(table=table, poses={n: SimpleNamespace(centre=c) for n, c in centres.items()})
    shift = np.eye(4)
    shift[0, 3] = junction_shift

    class Junctions:
        def __init__(self, *args):
            pass

        def __call__(self, r, t):
            return shift if (r, t) == (0, 2) else None

    monkeypatch.setattr(verdict, "Junctions", Junctions)
    segments = [names[:5], names[5:6], names[6:]]
    chained = [np.eye(4), None, shift]
    opts = verdict.RegistrationOptions.from_config()
    position = {n: k for k, n in enumerate(names)}
    found = verdict.group_segments(segments, chained, ev, opts,
                                   lambda x, y: abs(position[x] - position[y]) <= opts.sequence_window)
    assert sorted(sorted(position[n] for n in g["images"]) for g in found.values()) == groups


def test_the_mapper_continues_a_refined_model_only_for_images_it_can_register(tmp_path, monkeypatch):
    """An unregistered image without any verified pair has no correspondence to be registered
    by: the refined model is returned as it is, without starting the incremental mapper (which
    would bundle-adjust the whole model once more). An unregistered image with pairs is tried."""
    import pycolmap

    from semval.registration import refine

    database, rec = _hand_fold(tmp_path, set())
    with pycolmap.Database.open(str(database)) as db:
        db.write_image(pycolmap.Image(name="stray.jpg", camera_id=1))
    started = []

    def mapping(*args, **kwargs):
        started.append(args)
        return {}
    monkeypatch.setattr(refine.pycolmap, "incremental_mapping", mapping)
    paired = {f"frame_{i:04d}.jpg" for i in range(16)}  # the ring's frames, each matched to its neighbours
    model, added = refine.register_rest(rec, database, tmp_path, tmp_path, 0, 1, paired)
    assert (model, added, started) == (rec, 0, [])
    rec.deregister_frame(rec.image(16).frame_id)
    model, added = refine.register_rest(rec, database, tmp_path, tmp_path, 0, 1, paired)
    assert (model, added, len(started)) == (rec, 0, 1)


@pytest.mark.parametrize("second_fixes", [True, False])
def test_a_repair_left_with_suspects_is_repaired_again_and_kept_only_when_better(tmp_path, monkeypatch,
                                                                                   second_fixes):
    """The hand fold (frames 4-9 folded) refined into a model with frames 4-6 still folded: better
    than the raw run (13 images trusted, not 10), kept, and with suspects left, so the repair
    makes a second pass from it, with no re-mapping in the first. Where that pass gives the
    unfolded ring it is kept (two passes); where it gives the same half-mended model back it
    is not better, the deferred re-mapping is made (and, the ring mapping only in part, not
    better either), and the first pass's model stays the repaired run."""
    import pycolmap

    from semval.sfm.mapping import read_run_result

    (tmp_path / "half").mkdir()
    (tmp_path / "truth").mkdir()
    _, half = _hand_fold(tmp_path / "half", set(range(4, 7)))
    _, truth = _hand_fold(tmp_path / "truth", set())
    raw_centre = []

    def refined(rec):
        """Half mended from the raw fold (frame 8 where the raw run put it), else the second pass."""
        centre = rec.find_image_with_name("frame_0008.jpg").projection_center()
        raw_centre[:] = raw_centre or [centre]
        from_raw = np.allclose(centre, raw_centre[0])
        return pycolmap.Reconstruction(half if from_raw or not second_fixes else truth)

    result, run, out, _ = _hand_fold_repair(tmp_path, monkeypatch, True, refined)
    assert result.repair_decision == "kept" and result.repair_path == "refined"
    first_pass, later = result.repair.split("; pass 2: ", 1)
    # a re-mapping waits for a pass whose refinement is not better (or the last pass)
    assert "remapped: re-mapped" not in first_pass
    assert ("pass 2, re-mapped: " in later) == (not second_fixes)
    assert result.repair_passes == (2 if second_fixes else 1)
    assert read_run_result(out / "reconstruction.json").repair_passes == result.repair_passes
    repaired = pycolmap.Reconstruction(str(out / "sparse"))
    expected = truth if second_fixes else half
    for image in expected.images.values():
        np.testing.assert_allclose(repaired.find_image_with_name(image.name).projection_center(),
                                   image.projection_center(), atol=1e-6)


def test_sequence_neighbours_follow_the_capture_order_not_the_names():
    """Renamed photos ordered by their EXIF times: the pairs the repair never removes are the
    neighbours in time, not in name; without capture order there are none."""
    from dataclasses import replace

    from semval.registration.order import CaptureOrder
    from semval.registration.repair import sequence_neighbours
    from semval.registration.verdict import RegistrationOptions, Verdict

    names = ["d.jpg", "a.jpg", "c.jpg", "b.jpg", "e.jpg"]  # in capture order; e.jpg not registered
    images = pd.DataFrame({"image_name": sorted(names), "registered": [True, True, True, True, False]})
    options = replace(RegistrationOptions.from_config(), sequence_window=1)
    near = sequence_neighbours(Verdict(images, pd.DataFrame(), ordered=True, order="exif"),
                               CaptureOrder("exif", sequence=names), options)
    assert near("d.jpg", "a.jpg") and near("c.jpg", "b.jpg") and near("a.jpg", "c.jpg")
    assert not near("a.jpg", "b.jpg") and not near("d.jpg", "c.jpg") and not near("b.jpg", "e.jpg")
    unordered = sequence_neighbours(Verdict(images, pd.DataFrame()), CaptureOrder("none"), options)
    assert not unordered("d.jpg", "a.jpg")
