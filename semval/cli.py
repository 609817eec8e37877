"""The command line of the workflow's stages: ``semval STAGE ...`` (or ``python -m semval``).

Each Snakemake rule calls one subcommand, and each subcommand parses its arguments and
calls one stage function of the package with explicit input and output paths and, where
the stage has settings, one config block (JSON, defaults filled by the config schema).
``--log FILE`` sends everything the stage prints, COLMAP's glog output included, to FILE;
a bad-input error is also printed as one line on the terminal (semval.runner).
"""

from __future__ import annotations

import argparse
import importlib
import json
from dataclasses import dataclass, fields
from pathlib import Path

from semval.evaluation.files import CompareFiles, ScoreFiles
from semval.meshing.files import DenseFiles, MeshFiles
from semval.registration.files import CaptureOrderFiles, RegistrationFiles, RepairFiles
from semval.report.files import (
    AggregateFiles,
    PointsAllFiles,
    ProvenanceFiles,
    ReportFiles,
    ScreenshotFiles,
    StatisticsFiles,
    SummaryFiles,
)
from semval.runner import run_stage
from semval.semantics.files import ClassFractionsFiles, SegmentFiles
from semval.sfm.files import ExtractFiles, FeaturesFiles, GateFiles, IngestFiles, ReconstructFiles
from semval.stage_files import add_arguments, flag, from_arguments
from semval.synthetic.files import SynthesizeFiles
from semval.validation.outputs import ValidateFiles, ValidationOutputs


def _resolve(target: str):
    """``module:name`` imported only when its command runs (light commands stay light)."""
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class Block:
    """A config block a stage receives as ``--flag JSON``, handed to it as keyword ``flag``:
    read by ``options`` (``module:Class``, its ``from_config`` fills the schema's defaults), or
    as the mapping itself."""

    flag: str
    block: str
    options: str | None = None

    def add_to(self, parser: argparse.ArgumentParser) -> None:
        described = (f"`{self.block}:`, the config's block as JSON (defaults filled by the schema)" if self.options
                     else f"{self.block}, as JSON")
        parser.add_argument(flag(self.flag), dest=self.flag, default="{}", help=described)

    def value(self, text: str):
        block = json.loads(text) if text else {}
        return _resolve(self.options).from_config(block) if self.options else block


@dataclass(frozen=True)
class Stage:
    """A subcommand: the stage function it calls (``module:function``), the dataclasses of
    its files (their fields are its flags) and its config blocks. The function takes one value
    per files class, in order, and the blocks by keyword; with ``unpack`` it takes the single
    files class's fields by keyword instead (stages with few files)."""

    name: str
    help: str
    function: str
    files: tuple[type, ...]
    blocks: tuple[Block, ...] = ()
    unpack: bool = False

    def add_to(self, sub) -> None:
        parser = sub.add_parser(self.name, help=self.help)
        parser.set_defaults(stage=self)
        for cls in self.files:
            add_arguments(parser, cls)
        for block in self.blocks:
            block.add_to(parser)

    def arguments(self, args: argparse.Namespace) -> tuple[list, dict]:
        """The positional and keyword arguments the stage function receives."""
        files = [from_arguments(cls, args) for cls in self.files]
        blocks = {block.flag: block.value(getattr(args, block.flag)) for block in self.blocks}
        if self.unpack:
            (single,) = files
            return [], {f.name: getattr(single, f.name) for f in fields(single)} | blocks
        return files, blocks

    def call(self, args: argparse.Namespace):
        positional, keywords = self.arguments(args)
        return _resolve(self.function)(*positional, **keywords)


SCENE = Block("scene_config", "the scene's block", None)
SEGMENTATION = Block("segmentation", "the scene's resolved segmentation block", None)
EVALUATION_OPTIONS = "semval.evaluation.options:EvaluationOptions"
EVALUATION = Block("evaluation", "evaluation", EVALUATION_OPTIONS)
REGISTRATION = Block("options", "registration", "semval.registration.verdict:RegistrationOptions")

STAGES = (
    Stage("synthesize", "render the synthetic square", "semval.synthetic.render:render_scene", (SynthesizeFiles,),
          (Block("options", "synthetic", "semval.synthetic.scene:SyntheticOptions"),), unpack=True),
    Stage("ingest", "copy/extract a scene's images and write the manifest", "semval.sfm.ingest:ingest_scene",
          (IngestFiles,), (SCENE,), unpack=True),
    Stage("extract-features", "SIFT features of one chunk of the images, on one thread",
          "semval.sfm.features:extract_stage", (ExtractFiles,), (SCENE,), unpack=True),
    Stage("features", "chunk databases merged into database.db, and matched", "semval.sfm.features:features_stage",
          (FeaturesFiles,), (SCENE,)),
    Stage("reconstruct", "one seeded mapping run", "semval.sfm.mapping:reconstruct_stage", (ReconstructFiles,),
          (Block("options", "mapping", "semval.sfm.mapping:MappingOptions"),)),
    Stage("gate", "semantic match gating of a scene's database", "semval.sfm.gating:gate_stage", (GateFiles,),
          (SEGMENTATION, Block("options", "gating", "semval.sfm.gating:GatingOptions"))),
    Stage("segment", "label one chunk of a scene's images", "semval.semantics.chunks:segment_stage",
          (SegmentFiles,), (SEGMENTATION,)),
    Stage("class-fractions", "merge a scene's chunks: class fractions and the labels/, confidence/, labels_vis/ "
          "folders", "semval.semantics.merge:merge_stage", (ClassFractionsFiles,), unpack=True),
    Stage("validate", "labelled observations, validators, corrected models", "semval.validation.stage:validate_run",
          (ValidateFiles, ValidationOutputs),
          (SEGMENTATION, Block("options", "validation", "semval.validation.stage:ValidationOptions"))),
    Stage("score", "GT camera errors and GT-erroneous points per stage", "semval.evaluation.scoring:score_run",
          (ScoreFiles,), (Block("options", "evaluation", EVALUATION_OPTIONS),)),
    Stage("mesh", "Poisson and Delaunay meshes of the raw and validated points, scored",
          "semval.meshing.stage:mesh_run", (MeshFiles,),
          (Block("options", "meshing", "semval.meshing.stage:MeshingOptions"), EVALUATION)),
    Stage("dense", "dense MVS (needs CUDA): undistortion, PatchMatch stereo, fusion", "semval.meshing.dense:dense_run",
          (DenseFiles,), (Block("options", "dense", "semval.meshing.dense:DenseOptions"),), unpack=True),
    Stage("points-all", "points_all.ply: every raw point with its stage and GT fields",
          "semval.report.point_cloud:points_all_stage", (PointsAllFiles,), unpack=True),
    Stage("compare", "pairwise run alignment and the ranking of a scene's runs",
          "semval.evaluation.compare:compare_scene", (CompareFiles,), (Block("options", "evaluation", EVALUATION_OPTIONS),)),
    Stage("capture-order", "the scene's capture order and the evidence for it",
          "semval.registration.order:capture_order_stage", (CaptureOrderFiles,),
          (Block("options", "registration", "semval.registration.order:OrderOptions"),)),
    Stage("registration", "the run's per-image registration verdict (folds)",
          "semval.registration.verdict:registration_stage", (RegistrationFiles,), (REGISTRATION, EVALUATION)),
    Stage("repair", "refine or re-map {run}-repaired without the pairs the verdict blames",
          "semval.registration.repair:repair_stage", (RepairFiles,),
          (REGISTRATION, Block("mapping", "mapping", "semval.sfm.mapping:MappingOptions"),
           Block("repair", "repair", "semval.registration.refine:RepairOptions"))),
    Stage("statistics", "the run's statistics table", "semval.report.run_statistics:run_statistics",
          (StatisticsFiles,)),
    Stage("provenance", "software versions, model checksums, the resolved config",
          "semval.report.provenance:write_provenance", (ProvenanceFiles,),
          (Block("config", "the resolved config", None),), unpack=True),
    Stage("aggregate", "all runs' tables and the statistics report", "semval.report.tables:aggregate",
          (AggregateFiles,), unpack=True),
    Stage("report", "the self-contained HTML report and its figures", "semval.report.html:build_report",
          (ReportFiles,), (Block("inputs", "each scene's files and each run's, by name (semval.report.inputs)"),),
          unpack=True),
    Stage("summary", "where the tables and report are, headline figures, rankings",
          "semval.report.summary:print_summary", (SummaryFiles,), unpack=True),
    Stage("screenshot", "a small PNG of the top of the report in headless Chromium",
          "semval.report.screenshot:small_screenshot", (ScreenshotFiles,), unpack=True),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="semval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--log", type=Path, default=None, help="file receiving all output")
    sub = parser.add_subparsers(dest="command", required=True)
    for stage in STAGES:
        stage.add_to(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_stage(args.log, lambda: args.stage.call(args))
