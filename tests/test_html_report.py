"""The HTML report renders every section of a tiny scene built from synthetic inputs (~5 s;
the same files the workflow writes, without running COLMAP)."""

import base64
import re

import numpy as np
import pandas as pd
import pycolmap
from test_scoring import _gt_and_points, _obs, _run

from semval.evaluation.compare import compare_scene
from semval.evaluation.options import EvaluationOptions
from semval.evaluation.scoring import score_run
from semval.report.html import SECTIONS, build_report, ranking_summary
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
                      "gt_misregistered": [g == 1 for g in group]}).to_parquet(run_dir / "registration.parquet")
        score_run("tiny", run, run_dir / "sparse", run_dir / "observations.parquet", scene / "gt",
                  run_dir / "scoring.parquet", EvaluationOptions.from_config())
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
    compare_scene("tiny", models, [scene / "runs" / r / "statistics.parquet" for r in models],
                  scene / "comparison" / "pairs.parquet", scene / "comparison" / "ranking.parquet",
                  scene / "manifest.csv", EvaluationOptions.from_config())


def test_report_renders_every_section(tmp_path):
    results = tmp_path / "results"
    _scene(results)
    index = build_report(results, results / "report" / "index.html", results / "report" / "figures",
                         results / "statistics.parquet", ["tiny"])
    page = index.read_text()
    for key in SECTIONS:
        assert f"id='tiny-{key}'" in page, key
    assert "Reconstruction Statistics for Raw Sparse Models" in page
    assert "Fraction of GT-erroneous points per stage" in page and "combined" in page
    assert "Top-ranked run is the GT-best run: <b>yes</b>" in page
    assert "this scene has no ground truth" not in page
    # Every section has content except gating, which these inputs do not run.
    assert page.count("class='note'") == 1 and "no gated runs" in page
    assert "folded: images in several groups" in page and "im3.jpg..im4.jpg" in page
    images = re.findall(r"src='data:image/png;base64,([^']+)'", page)
    assert len(images) == 2 + 4  # two top-down views, matches, classes, precision/recall, heatmap
    assert all(base64.b64decode(data)[:4] == b"\x89PNG" for data in images)
    pngs = sorted(p.name for p in (results / "report" / "figures" / "tiny").glob("*.png"))
    assert pngs == ["classes.png", "matches.png", "precision_recall.png", "topdown-global-seed0.png",
                    "topdown-incremental-seed0.png", "variability.png"]
    assert "src='http" not in page and "<link" not in page  # self-contained
    text = ranking_summary(results)
    assert str(index) in text and "1. incremental-seed0" in text and "GT-best: yes" in text


def test_report_of_a_scene_without_inputs_still_has_every_section(tmp_path):
    results = tmp_path / "results"
    (results / "empty" / "runs").mkdir(parents=True)
    page = build_report(results, tmp_path / "index.html", tmp_path / "figures", results / "statistics.parquet",
                        ["empty"]).read_text()
    for key in SECTIONS:
        assert f"id='empty-{key}'" in page, key
    assert "this scene has no ground truth" in page
