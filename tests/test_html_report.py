"""The HTML report renders every section of a tiny scene built from synthetic inputs (~5 s;
the same files the workflow writes, without running COLMAP)."""

import base64
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap
from PIL import Image
from test_scoring import _gt_and_points, _obs, _run

from semval.config import block_defaults
from semval.evaluation.compare import compare_scene
from semval.evaluation.files import CompareFiles, ScoreFiles
from semval.evaluation.options import EvaluationOptions
from semval.evaluation.scoring import score_run
from semval.meshing import mesh_file_names
from semval.meshing.files import MeshFiles
from semval.meshing.stage import MeshingOptions, mesh_run
from semval.report.html import SECTIONS, build_report, ranking_summary
from semval.report.inputs import scene_inputs
from semval.statistics import rows_to_frame, statistics_row


def _database(path, names):
    db = pycolmap.Database.open(str(path))
    camera_id = db.write_camera(pycolmap.Camera(model="PINHOLE", width=200, height=150,
                                                params=[150, 150, 100, 75]))
    ids = [db.write_image(pycolmap.Image(name=name, camera_id=camera_id)) for name in names]
    for a, b in zip(ids, ids[1:]):
        geometry = pycolmap.TwoViewGeometry()
        geometry.inlier_matches = np.array([[0, 0], [1, 1], [2, 2]], dtype=np.uint32)
        db.write_two_view_geometry(a, b, geometry)
    db.close()


def _scene(results):
    gt, points = _gt_and_points()
    scene = results / "tiny"
    (scene / "gt").mkdir(parents=True)
    gt.write_binary(str(scene / "gt"))
    names = sorted(im.name for im in gt.images.values())
    pd.DataFrame({"name": names}).to_csv(scene / "manifest.csv", index=False)
    _database(scene / "database.db", names)
    pd.DataFrame({"image_name": np.repeat(names, 2), "class_id": [2, 13] * len(names),
                  "class_name": ["building", "car"] * len(names), "fraction": [0.8, 0.2] * len(names)}
                 ).to_parquet(scene / "class_fractions.parquet")
    stats, models = [], {}
    gt_centres = {im.name: im.projection_center() for im in gt.images.values()}
    for run, swap in (("incremental-seed0", None), ("global-seed0", (3, 4, 17))):
        run_dir = scene / "runs" / run
        (run_dir / "sparse").mkdir(parents=True)
        rec = _run(gt, points, swap=swap)
        rec.write_binary(str(run_dir / "sparse"))
        obs = _obs(rec)
        obs["label_id"] = np.where(obs.point3D_id % 5 == 0, 13, 2).astype(np.uint8)
        obs["label"] = np.where(obs.label_id == 13, "car", "building")
        obs["drop_consistent"] = ((obs.image_id == 3) & obs.point3D_id.isin([5, 18]) & (swap is not None)).to_numpy()
        obs["drop_static"] = (obs.label_id == 13).to_numpy()
        obs["drop_validated"] = obs.drop_consistent | obs.drop_static
        obs.to_parquet(run_dir / "observations.parquet")
        # the swapped run's verdict: images 3 and 4 in a second group
        group = [int(n in ("im3.jpg", "im4.jpg")) if swap else 0 for n in names]
        pd.DataFrame({"image_name": names, "registered": True, "group": group,
                      "misregistered": [g == 1 for g in group], "verdict": ["misregistered" if g else "ok" for g in group],
                      "gt_misregistered": [g == 1 for g in group],
                      "gt_centre_error": [1.5 if g else 0.01 for g in group],
                      "gt_rotation_error_deg": [170.0 if g else 0.2 for g in group],
                      **{f"gt_centre_{axis}": [gt_centres[n][k] for n in names] for k, axis in enumerate("xyz")}}
                     ).to_parquet(run_dir / "registration.parquet")
        # the run drawn in the GT frame: its similarity to GT is the identity
        (run_dir / "registration.json").write_text(json.dumps({"gt_alignment": {
            "scale": 1.0, "rotation": np.eye(3).tolist(), "translation": [0.0, 0.0, 0.0], "inliers": len(names),
            "threshold": 0.5}}))
        score_run(ScoreFiles(scene="tiny", run=run, model=run_dir / "sparse", observations=run_dir / "observations.parquet",
                             ground_truth=scene / "gt", output=run_dir / "scoring.parquet"), EvaluationOptions.from_config())
        mesh_run(MeshFiles(scene="tiny", run=run, model=run_dir / "sparse", observations=run_dir / "observations.parquet",
                           output_dir=run_dir / "mesh", table=run_dir / "mesh.parquet"), MeshingOptions.from_config(),
                 EvaluationOptions.from_config({"threshold_fraction": 0.05}))
        fields = dict(scene="tiny", run=run, mapper=run.split("-")[0], seed=0)
        rows = [statistics_row(rec, stage="raw", gt_fraction_within=1.0 if swap is None else 0.8,
                               gt_median_centre_error=0.0, **fields)]
        for stage in ("consistent", "static", "validated"):
            rows.append(statistics_row(rec, stage=stage, violation_points=int(
                obs[obs[f"drop_{stage}"]].point3D_id.nunique()), **fields))
        table = rows_to_frame(rows)
        table.to_parquet(run_dir / "statistics.parquet")
        stats.append(table)
        models[run] = run_dir / "sparse"
    pd.concat(stats, ignore_index=True).to_parquet(results / "statistics.parquet")
    compare_scene(CompareFiles(scene="tiny", run=[[run, str(path)] for run, path in models.items()],
                               statistics=[scene / "runs" / r / "statistics.parquet" for r in models],
                               pairs=scene / "comparison" / "pairs.parquet", ranking=scene / "comparison" / "ranking.parquet",
                               manifest=scene / "manifest.csv"), EvaluationOptions.from_config())


def _inputs(results, scene, runs):
    """The report rule's manifest for one scene of this test's layout (GT, meshes, no gating)."""
    return {scene: scene_inputs(str(results), scene, runs, ground_truth=True, gating=False, synthetic=False,
                                meshes=mesh_file_names())}


def _provenance(results):
    path = results / "report" / "provenance.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"software": {"pycolmap": "x"}, "models": {"tiny": {"masks": "labels"}},
              "config": {"scenes": {"tiny": {"images": "x", "segmentation": {"masks": "x", "classes": "cityscapes"}}},
                         "validation": block_defaults("validation")}}
    path.write_text(json.dumps(record))
    return path


def _images_and_labels(results, names):
    for folder in ("images", "labels"):
        (results / "tiny" / folder).mkdir(parents=True, exist_ok=True)
    for k, name in enumerate(names):
        labels = np.full((60, 80), 2, np.uint8)
        labels[40:, :] = 0
        labels[10:30, 10 + 5 * k:30 + 5 * k] = 13
        Image.fromarray(labels).save(results / "tiny" / "labels" / f"{Path(name).stem}.png")
        Image.fromarray(np.full((60, 80, 3), 120, np.uint8)).save(results / "tiny" / "images" / name)


def _built(tmp_path, monkeypatch):
    """The tiny scene's report, and every figure it drew."""
    from semval.report import figures as fg

    drawn = []
    save = fg.save_png

    def keep(fig, path=None, dpi=100):
        drawn.append((Path(path).name if path else "", fg.figure_problems(fig)))
        return save(fig, path, dpi)

    monkeypatch.setattr(fg, "save_png", keep)
    results = tmp_path / "results"
    _scene(results)
    names = sorted(pd.read_csv(results / "tiny" / "manifest.csv").name)
    _images_and_labels(results, names)
    index = build_report(_inputs(results, "tiny", ["global-seed0", "incremental-seed0"]), results / "statistics.parquet",
                         _provenance(results), results / "report" / "index.html", results / "report" / "figures")
    return results, index, drawn


def test_report_renders_every_section(tmp_path, monkeypatch):
    results, index, drawn = _built(tmp_path, monkeypatch)
    page = index.read_text()
    for key in (section.key for section in SECTIONS):
        assert f"id='tiny-{key}'" in page, key
    # the verdict panel says in words which run is folded, which images, and the ranking
    assert "folded: 2 images in another group" in page and "im3.jpg..im4.jpg" in page
    assert "1 of 2 runs folded (global-seed0)" in page
    assert "Ranked first without ground truth: incremental-seed0" in page
    assert "Is that the GT-best run? yes" in page
    assert re.search(r"GT cameras within \(&lt; [0-9.]+ m\)", page) and "Top-down views in the GT frame" in page
    assert "this scene has no ground truth" not in page
    # the long statistics tables are in statistics.html, not on the front page
    assert "Reconstruction Statistics for Raw Sparse Models" not in page and "statistics.html" in page
    assert "validated</code>) = consistency, motion removal and occlusion applied in sequence" in page
    assert "labels imported from masks" in page and page.count("id='provenance'") == page.count("<h2>Provenance</h2>") == 1
    # Every section has content except gating, which these inputs do not run.
    assert page.count("class='note'") == 1 and "no gated runs" in page
    images = re.findall(r"src='data:image/png;base64,([^']+)'", page)
    assert all(base64.b64decode(data)[:4] == b"\x89PNG" for data in images)
    pngs = sorted(p.name for p in (results / "report" / "figures" / "tiny").glob("*.png"))
    assert pngs == ["classes.png", "funnel.png", "matches.png", "point_labels.png", "precision_recall.png",
                    "segmentation.png", "surfaces.png", "topdown-global-seed0.png", "topdown-incremental-seed0.png",
                    "variability.png"]
    assert len(images) == len(pngs)
    assert "src='http" not in page and "<link" not in page  # self-contained
    text = ranking_summary(results)
    assert str(index) in text and "1. incremental-seed0" in text and "GT-best: yes" in text


def test_every_figure_has_a_legend_and_axis_labels_and_holds_its_cameras(tmp_path, monkeypatch):
    _, _, drawn = _built(tmp_path, monkeypatch)
    assert len(drawn) == 10
    assert [(name, problems) for name, problems in drawn if problems] == []


def test_a_camera_far_off_is_drawn_on_the_border():
    from semval.report import figures as fg

    gt, points = _gt_and_points()
    rec = _run(gt, points)
    obs = _obs(rec)
    obs["label_id"], obs["label"] = np.uint8(2), "building"
    obs["drop_validated"] = False
    scene = fg.top_down_scene(obs, rec)
    scene.centres[0] = [2363.0, 0.0, 0.0]
    figure = fg.top_down_figure(scene, "thrown", {2: "building"}, fg.label_palette(obs))
    assert fg.figure_problems(figure) == []
    border = [c for ax in figure.axes for c in ax.collections if c.get_gid() == "cameras" and
              c.get_offsets().shape[0] == 1]
    assert border, "the far camera has its own border marker"
    assert any("beyond the border" in t.get_text() for t in figure.legends[0].get_texts())


def test_report_of_a_scene_without_inputs_still_has_every_section(tmp_path):
    results = tmp_path / "results"
    (results / "empty" / "runs").mkdir(parents=True)
    page = build_report(_inputs(results, "empty", []), results / "statistics.parquet", _provenance(results),
                        tmp_path / "index.html", tmp_path / "figures").read_text()
    for key in (section.key for section in SECTIONS):
        assert f"id='empty-{key}'" in page, key
    assert "this scene has no ground truth" in page


def test_the_gt_frame_view_is_level_with_the_gt_cameras_whatever_the_runs_tilt():
    """An alignment fitted to a few centres on an arc can tilt a run; the top-down view of the
    GT frame takes its up direction from the GT cameras (registration.parquet's gt_up_*)."""
    from semval.report import figures as fg

    gt, points = _gt_and_points()
    rec = _run(gt, points)
    obs = _obs(rec)
    obs["label_id"], obs["label"], obs["drop_validated"] = np.uint8(2), "building", False
    names = sorted(im.name for im in rec.images.values())
    table = pd.DataFrame({"image_name": names, "registered": True, "misregistered": False,
                          "gt_misregistered": False, "gt_centre_x": 0.0, "gt_centre_y": 0.0, "gt_centre_z": 0.0,
                          "gt_up_x": 0.0, "gt_up_y": 0.6, "gt_up_z": 0.8})
    tilt = pycolmap.Rotation3d(np.array([0.3, 0.0, 0.0])).matrix()
    alignment = {"scale": 1.0, "rotation": tilt.tolist(), "translation": [0, 0, 0], "inliers": 3, "threshold": 0.1}
    scene = fg.top_down_scene(obs, rec, table, alignment)
    np.testing.assert_allclose(scene.up, [0.0, 0.6, 0.8])
    assert scene.in_gt_frame


def test_gated_runs_sit_beside_the_ungated_run_of_the_same_mapper_and_seed():
    from semval.report.html import gating_comparison

    runs = ["incremental-seed0", "incremental-seed0-repaired", "incremental-seed0-semantic",
            "incremental-seed0-semantic-repaired"]
    frame = pd.DataFrame({"run": runs, "stage": "raw", "gating": ["none", "none", "semantic", "semantic"],
                          "registered_images": [10, 11, 12, 13], "points": [100, 110, 120, 130]})
    table = gating_comparison(frame).set_index("run (ungated / gated)")
    assert table.loc["incremental-seed0", "registered"] == "10 / 12"
    assert table.loc["incremental-seed0-repaired", "points"] == "110 / 130"
    assert len(table) == 2
