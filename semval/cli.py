"""The command line of the workflow's stages: ``semval STAGE ...`` (or ``python -m semval``).

Each Snakemake rule calls one subcommand, and each subcommand parses its arguments and
calls one stage function of the package with explicit input and output paths and, where
the stage has settings, one config block (JSON, defaults filled by the config schema).
``--log FILE`` sends everything the stage prints, COLMAP's glog output included, to FILE;
a bad-input error is also printed as one line on the terminal (semval.runner).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from semval.meshing.files import MeshFiles
from semval.registration.files import RegistrationFiles, RepairFiles
from semval.runner import run_stage
from semval.stage_files import add_path_arguments, from_arguments
from semval.validation.outputs import ValidationOutputs


def _json(text: str) -> dict:
    return json.loads(text) if text else {}


def cmd_synthesize(args) -> None:
    from semval.synthetic.render import render_scene
    from semval.synthetic.scene import SyntheticOptions

    render_scene(SyntheticOptions.from_config(_json(args.options)), args.output)


def cmd_ingest(args) -> None:
    from semval.sfm.ingest import ingest_scene

    ingest_scene(args.scene, _json(args.scene_config), args.images, args.manifest, args.synthetic)


def cmd_extract_features(args) -> None:
    from semval.sfm.features import extract_stage

    extract_stage(_json(args.scene_config), args.images, args.manifest, args.chunk, args.chunks, args.output)


def cmd_features(args) -> None:
    from semval.sfm.features import features_stage

    features_stage(args.scene, _json(args.scene_config), args.database, args.summary, args.threads,
                   args.chunks, args.images, args.manifest)


def cmd_reconstruct(args) -> None:
    from semval.sfm.mapping import MappingOptions, reconstruct_stage

    reconstruct_stage(args.database, args.images, args.output, args.result, args.mapper,
                      args.seed, args.threads, MappingOptions.from_config(_json(args.options)))


def cmd_gate(args) -> None:
    from semval.sfm.gating import GatingOptions, gate_stage

    gate_stage(args.database, args.labels, _json(args.segmentation), GatingOptions.from_config(_json(args.options)),
               args.output, args.stats, args.pairs, args.scene)


def cmd_segment(args) -> None:
    from semval.semantics.chunks import segment_stage

    segment_stage(_json(args.segmentation), args.images, args.manifest, args.chunk, args.chunks,
                  args.output_dir, args.output, args.threads)


def cmd_class_fractions(args) -> None:
    from semval.semantics.chunks import merge_stage

    merge_stage(args.chunks, args.output, args.labels, args.confidence, args.labels_vis)


def cmd_validate(args) -> None:
    from semval.validation.stage import ValidationOptions, validate_run

    outputs = from_arguments(ValidationOutputs, args)
    validate_run(args.scene, args.run, args.model, args.result, args.labels, _json(args.segmentation),
                 outputs, ValidationOptions.from_config(_json(args.options)))


def cmd_score(args) -> None:
    from semval.evaluation.scoring import EvaluationOptions, score_run

    score_run(args.scene, args.run, args.model, args.observations, args.ground_truth, args.output,
              EvaluationOptions.from_config(_json(args.options)), args.points)


def cmd_mesh(args) -> None:
    from semval.evaluation.options import EvaluationOptions
    from semval.meshing.stage import MeshingOptions, mesh_run

    files = from_arguments(MeshFiles, args)
    mesh_run(args.scene, args.run, files, MeshingOptions.from_config(_json(args.options)),
             EvaluationOptions.from_config(_json(args.evaluation)).threshold_fraction)


def cmd_dense(args) -> None:
    from semval.meshing.dense import DenseOptions, dense_run

    dense_run(args.model, args.images, args.workspace, args.fused, DenseOptions.from_config(_json(args.options)))


def cmd_points_all(args) -> None:
    from semval.report.point_cloud import points_all_stage

    points_all_stage(args.model, args.observations, args.gt_points, args.output)


def cmd_compare(args) -> None:
    from semval.evaluation.compare import compare_scene
    from semval.evaluation.scoring import EvaluationOptions

    compare_scene(args.scene, {run: Path(model) for run, model in args.run}, args.statistics,
                  args.pairs, args.ranking, args.manifest, EvaluationOptions.from_config(_json(args.options)))


def cmd_capture_order(args) -> None:
    from semval.registration.order import OrderOptions, capture_order_stage

    capture_order_stage(args.scene, args.source, args.matching, args.order, args.database, args.images, args.output,
                        OrderOptions.from_config(_json(args.options)))


def cmd_registration(args) -> None:
    from semval.evaluation.options import EvaluationOptions
    from semval.registration.verdict import RegistrationOptions, registration_stage

    registration_stage(args.scene, args.run, from_arguments(RegistrationFiles, args),
                       RegistrationOptions.from_config(_json(args.options)),
                       EvaluationOptions.from_config(_json(args.evaluation)).threshold_fraction)


def cmd_repair(args) -> None:
    from semval.registration.refine import RepairOptions
    from semval.registration.repair import repair_stage
    from semval.registration.verdict import RegistrationOptions
    from semval.sfm.mapping import MappingOptions

    repair_stage(from_arguments(RepairFiles, args), args.threads, RegistrationOptions.from_config(_json(args.options)),
                 MappingOptions.from_config(_json(args.mapping)), RepairOptions.from_config(_json(args.repair)))


def cmd_statistics(args) -> None:
    from semval.report.run_statistics import run_statistics

    run_statistics(args.scene, args.run, args.model, args.result, args.output, args.stage_tables,
                   args.gating, args.registration, args.scoring, args.mesh)


def cmd_provenance(args) -> None:
    from semval.report.provenance import write_provenance

    write_provenance(_json(args.config), args.output, args.results)


def cmd_aggregate(args) -> None:
    from semval.report.tables import aggregate

    aggregate(args.tables, args.output, args.markdown, args.html, args.provenance)


def cmd_report(args) -> None:
    from semval.report.html import build_report

    build_report(args.results, args.output, args.figures, args.statistics, args.scene, args.provenance)


def cmd_summary(args) -> None:
    from semval.report.html import ranking_summary
    from semval.report.summary import summarise

    print(summarise(args.results), flush=True)
    print(ranking_summary(args.results), flush=True)


def cmd_screenshot(args) -> None:
    from semval.report.screenshot import small_screenshot

    path, size = small_screenshot(args.page, args.output, args.width, args.height, args.max_bytes)
    print(f"{path}: {size / 1000:.0f} kB", flush=True)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="semval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--log", type=Path, default=None, help="file receiving all output")
    sub = parser.add_subparsers(dest="command", required=True)

    def stage(name: str, func, help: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help)
        p.set_defaults(func=func)
        return p

    block = "the config's block as JSON (defaults filled by the schema)"

    p = stage("synthesize", cmd_synthesize, "render the synthetic square")
    p.add_argument("--options", default="{}", help="the scene's `synthetic:` block as JSON")
    p.add_argument("--output", type=Path, required=True)

    p = stage("ingest", cmd_ingest, "copy/extract a scene's images and write the manifest")
    p.add_argument("--scene", required=True)
    p.add_argument("--scene-config", default="{}", help="the scene's block as JSON")
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--synthetic", type=Path, default=None)

    p = stage("extract-features", cmd_extract_features, "SIFT features of one chunk of the images, on one thread")
    p.add_argument("--scene-config", default="{}", help="the scene's block as JSON")
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--chunk", type=int, required=True, help="this chunk's index, from 0")
    p.add_argument("--chunks", type=int, required=True, help="how many chunks the images are split into")
    p.add_argument("--output", type=Path, required=True, help="the chunk's database")

    p = stage("features", cmd_features, "chunk databases merged into database.db, and matched")
    p.add_argument("--scene", required=True)
    p.add_argument("--scene-config", default="{}", help="the scene's block as JSON")
    p.add_argument("--chunks", type=Path, nargs="+", default=None,
                   help="the extract-features databases (in any order); without them the images are extracted "
                        "here, in --threads chunks at once")
    p.add_argument("--images", type=Path, default=None, help="(without --chunks) the images")
    p.add_argument("--manifest", type=Path, default=None, help="(without --chunks) the image list")
    p.add_argument("--database", type=Path, required=True)
    p.add_argument("--summary", type=Path, required=True)
    p.add_argument("--threads", type=int, required=True,
                   help="matching processes (one matching thread each: the database is the same for any count)")

    p = stage("reconstruct", cmd_reconstruct, "one seeded mapping run")
    p.add_argument("--database", type=Path, required=True)
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--result", type=Path, required=True)
    p.add_argument("--mapper", required=True)
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--threads", type=int, required=True)
    p.add_argument("--options", default="{}", help=f"`mapping:`, {block}")

    p = stage("gate", cmd_gate, "semantic match gating of a scene's database")
    p.add_argument("--scene", required=True)
    p.add_argument("--database", type=Path, required=True)
    p.add_argument("--labels", type=Path, required=True, help="the scene's labels/ directory")
    p.add_argument("--segmentation", default="{}", help="the scene's segmentation block as JSON")
    p.add_argument("--options", default="{}", help=f"`gating:`, {block}")
    p.add_argument("--output", type=Path, required=True, help="the gated database")
    p.add_argument("--stats", type=Path, required=True, help="one-row Parquet table")
    p.add_argument("--pairs", type=Path, required=True, help="per-pair Parquet table")

    p = stage("segment", cmd_segment, "label one chunk of a scene's images")
    p.add_argument("--segmentation", default="{}", help="the scene's segmentation block as JSON")
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--chunk", type=int, required=True)
    p.add_argument("--chunks", type=int, required=True, help="chunks planned for the scene")
    p.add_argument("--output-dir", type=Path, required=True, help="the chunk's labels/, confidence/, labels_vis/")
    p.add_argument("--output", type=Path, required=True, help="the chunk's class fractions table")
    p.add_argument("--threads", type=int, required=True)

    p = stage("class-fractions", cmd_class_fractions,
              "merge a scene's chunks: class fractions and the labels/, confidence/, labels_vis/ folders")
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--labels", type=Path, required=True)
    p.add_argument("--confidence", type=Path, required=True)
    p.add_argument("--labels-vis", type=Path, required=True)
    p.add_argument("chunks", type=Path, nargs="+", help="chunk tables, each beside its chunk folder")

    p = stage("validate", cmd_validate, "labelled observations, validators, corrected models")
    p.add_argument("--scene", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--result", type=Path, required=True)
    p.add_argument("--labels", type=Path, required=True)
    p.add_argument("--segmentation", default="{}")
    p.add_argument("--options", default="{}", help=f"`validation:`, {block}")
    add_path_arguments(p, ValidationOutputs)

    p = stage("score", cmd_score, "GT camera errors and GT-erroneous points per stage")
    p.add_argument("--scene", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--observations", type=Path, required=True)
    p.add_argument("--ground-truth", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--points", type=Path, required=True, help="gt_points.parquet: the raw points' GT verdict")
    p.add_argument("--options", default="{}", help=f"`evaluation:`, {block}")

    p = stage("mesh", cmd_mesh, "Poisson and Delaunay meshes of the raw and validated points, scored")
    p.add_argument("--scene", required=True)
    p.add_argument("--run", required=True)
    add_path_arguments(p, MeshFiles)
    p.add_argument("--options", default="{}", help=f"`meshing:`, {block}")
    p.add_argument("--evaluation", default="{}", help=f"`evaluation:` (its threshold_fraction), {block}")

    p = stage("dense", cmd_dense, "dense MVS (needs CUDA): undistortion, PatchMatch stereo, fusion")
    p.add_argument("--model", type=Path, required=True, help="the run's validated/ model")
    p.add_argument("--images", type=Path, required=True, help="the scene's ingested images")
    p.add_argument("--workspace", type=Path, required=True, help="dense/: undistorted images, depth maps")
    p.add_argument("--fused", type=Path, required=True, help="fused/: the fused points as a COLMAP model")
    p.add_argument("--options", default="{}", help=f"`dense:`, {block}")

    p = stage("points-all", cmd_points_all, "points_all.ply: every raw point with its stage and GT fields")
    p.add_argument("--model", type=Path, required=True, help="the run's raw sparse/ model")
    p.add_argument("--observations", type=Path, required=True, help="the run's observations.parquet")
    p.add_argument("--gt-points", type=Path, default=None, help="the run's gt_points.parquet (scenes with GT)")
    p.add_argument("--output", type=Path, required=True)

    p = stage("compare", cmd_compare, "pairwise run alignment and the ranking of a scene's runs")
    p.add_argument("--scene", required=True)
    p.add_argument("--run", action="append", nargs=2, metavar=("RUN", "MODEL"), default=[],
                   help="a run id and its sparse/ model (repeat)")
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--pairs", type=Path, required=True)
    p.add_argument("--ranking", type=Path, required=True)
    p.add_argument("--options", default="{}", help=f"`evaluation:`, {block}")
    p.add_argument("statistics", type=Path, nargs="*")

    p = stage("capture-order", cmd_capture_order, "the scene's capture order and the evidence for it")
    p.add_argument("--scene", required=True)
    p.add_argument("--source", required=True, choices=["images", "video", "synthetic"])
    p.add_argument("--matching", required=True, choices=["exhaustive", "sequential"])
    p.add_argument("--order", required=True, help="the scene's `order:` (auto: decide from evidence)")
    p.add_argument("--database", type=Path, required=True, help="the scene's matched database")
    p.add_argument("--images", type=Path, required=True, help="the scene's ingested images (EXIF times)")
    p.add_argument("--options", default="{}", help=f"`registration:`, {block}")
    p.add_argument("--output", type=Path, required=True, help="capture_order.json")

    p = stage("registration", cmd_registration, "the run's per-image registration verdict (folds)")
    p.add_argument("--scene", required=True)
    p.add_argument("--run", required=True)
    add_path_arguments(p, RegistrationFiles)
    p.add_argument("--options", default="{}", help=f"`registration:`, {block}")
    p.add_argument("--evaluation", default="{}", help=f"`evaluation:`, {block}")

    p = stage("repair", cmd_repair, "refine or re-map {run}-repaired without the pairs the verdict blames")
    add_path_arguments(p, RepairFiles)
    p.add_argument("--options", default="{}", help=f"`registration:`, {block}")
    p.add_argument("--threads", type=int, required=True)
    p.add_argument("--mapping", default="{}", help=f"`mapping:`, {block}")
    p.add_argument("--repair", default="{}", help=f"`repair:`, {block}")

    p = stage("statistics", cmd_statistics, "the run's statistics table")
    p.add_argument("--scene", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--result", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--gating", required=True, help="the run's mapping variant")
    p.add_argument("--registration", type=Path, required=True, help="the run's registration.parquet")
    p.add_argument("--scoring", type=Path, default=None, help="the run's GT scoring table")
    p.add_argument("--mesh", type=Path, default=None, help="the run's mesh.parquet (meshing.enabled)")
    p.add_argument("stage_tables", type=Path, nargs="*", help="rows of the validated stages")

    p = stage("provenance", cmd_provenance, "software versions, model checksums, the resolved config")
    p.add_argument("--config", required=True, help="the resolved config as JSON")
    p.add_argument("--results", type=Path, required=True, help="the results folder (synthetic scenes' masks)")
    p.add_argument("--output", type=Path, required=True)

    p = stage("aggregate", cmd_aggregate, "all runs' tables and the statistics report")
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--markdown", type=Path, required=True)
    p.add_argument("--html", type=Path, required=True)
    p.add_argument("--provenance", type=Path, required=True)
    p.add_argument("tables", type=Path, nargs="*")

    p = stage("report", cmd_report, "the self-contained HTML report and its figures")
    p.add_argument("--results", type=Path, required=True)
    p.add_argument("--statistics", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--figures", type=Path, required=True)
    p.add_argument("--scene", action="append", required=True, help="a scene to report (repeat)")
    p.add_argument("--provenance", type=Path, required=True, help="provenance.json (config, versions, models)")

    p = stage("summary", cmd_summary, "where the tables and report are, headline figures, rankings")
    p.add_argument("--results", type=Path, default=Path("results"))

    p = stage("screenshot", cmd_screenshot, "a small PNG of the top of the report in headless Chromium")
    p.add_argument("--page", type=Path, required=True, help="the report (results/report/index.html)")
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--width", type=int, required=True, help="window width (px)")
    p.add_argument("--height", type=int, required=True, help="window height (px): the part of the page shown")
    p.add_argument("--max-bytes", type=int, required=True, help="shrink the PNG until it is this small")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_stage(args.log, lambda: args.func(args))
