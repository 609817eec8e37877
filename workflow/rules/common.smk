# Helpers shared by the rules: scenes, runs, the Python that runs the stages, resources.

import dataclasses
import functools
import json
import os
import re
import sys
from pathlib import Path

from snakemake_interface_executor_plugins.settings import DeploymentMethod

from semval.config import stage_settings
from semval.io import source_fingerprint, source_files
from semval.meshing import mesh_file_names
from semval.registration.order import OrderOptions
from semval.report.inputs import grouped, scene_inputs
from semval.semantics.config import LABEL_SPACE_KEYS, LABELLING_KEYS
from semval.sfm.features import EXTRACTION_KEYS, features_keys
from semval.sfm.ingest import image_count_hint, source_keys
from semval.runs import runs_grid
from semval.sfm.mapping import MAPPER_KEYS

SCENES = sorted(config["scenes"])
# The config's runs by id (semval.runs: {mapper}-seed{N}[-semantic], and with runs.repair
# each one's {run}-repaired, which the repair rule, not reconstruct, makes) and the mapped ones.
RUNS = runs_grid(config["runs"])
MAPPED_RUNS = {run: spec for run, spec in RUNS.items() if spec["repaired_from"] is None}

# Every rule runs one stage as `semval STAGE` (semval/cli.py). With --sdm conda the rules
# run in envs/semval.yaml, whose PATH has it first; otherwise it is the entry point beside
# the interpreter running Snakemake (the project's .venv), which need not be on the user's
# PATH: it is put first here, and local and cluster jobs inherit the environment.
envvars:
    "PATH",


if DeploymentMethod.CONDA not in workflow.deployment_settings.deployment_method:
    os.environ["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
CONDA_ENV = "../../envs/semval.yaml"


def alternatives(names):
    """A wildcard constraint matching exactly these names."""
    return "|".join(re.escape(name) for name in sorted(names, key=len, reverse=True)) or "none"


wildcard_constraints:
    scene=alternatives(SCENES),
    run=alternatives(RUNS),


def run_database(wildcards):
    """The database a run maps: the scene's, its semantically gated copy, or (a repaired run)
    the copy the repair rule edited."""
    return database_of(wildcards.scene, wildcards.run)


def database_of(scene, run):
    if RUNS[run]["repaired_from"]:
        return f"results/{scene}/runs/{run}/database.db"
    gated = RUNS[run]["gating"] == "semantic"
    return f"results/{scene}/database{'-semantic' if gated else ''}.db"


def scene_config(scene):
    return config["scenes"][scene]


def scene_settings(keys):
    """A param: the scene's settings among ``keys`` (those its stage reads; a function of the
    scene's block where that depends on it), as JSON."""
    def settings(wildcards):
        scene = scene_config(wildcards.scene)
        return json.dumps(stage_settings("scene", scene, keys(scene) if callable(keys) else keys), sort_keys=True)
    return settings


def is_synthetic(scene):
    return "synthetic" in scene_config(scene)


def synthetic_dir(wildcards):
    """The rendered square, an input only of synthetic scenes."""
    return f"results/{wildcards.scene}/synthetic" if is_synthetic(wildcards.scene) else []


def has_ground_truth(scene):
    return bool(is_synthetic(scene) or scene_config(scene).get("ground_truth"))


def ground_truth_input(wildcards):
    """What the scene's ground truth is read from: the rendered square, the configured model,
    or (one that failed the check at start, under --keep-going) the job that fails the scene."""
    if is_synthetic(wildcards.scene):
        return f"results/{wildcards.scene}/synthetic"
    if wildcards.scene in GROUND_TRUTH_ERRORS:
        # Snakemake sets --keep-going only after reading the Snakefile (and never for --report
        # and the like): without it the line stops the run before any job; with it only the
        # scene's jobs that need its ground truth fail, in the job that reports the line.
        settings = workflow.execution_settings
        if not (settings and settings.keep_going):
            raise WorkflowError(GROUND_TRUTH_ERRORS[wildcards.scene])
        return f"results/{wildcards.scene}/ground_truth.error"
    return scene_config(wildcards.scene).get("ground_truth", [])


def ground_truth_model(wildcards):
    """The COLMAP model of the scene's true cameras, or "" where the scene has none."""
    if is_synthetic(wildcards.scene):
        return f"results/{wildcards.scene}/synthetic/gt_sparse"
    return scene_config(wildcards.scene).get("ground_truth", "")


@functools.cache
def images_of(scene):
    """The scene's image count from config; cached, as every job's resources and the segment
    chunks ask for it and a folder listing or video probe per call adds up at 1,000 images."""
    return max(image_count_hint(scene_config(scene)), 1)


def scaled_mem(base_mb, per_image_mb):
    """mem_mb growing with the scene's image count (known from config before ingest)."""
    return lambda wildcards, attempt: int((base_mb + per_image_mb * images_of(wildcards.scene)) * attempt)


def scaled_runtime(base_min, per_image_min):
    """runtime (minutes) growing with the scene's image count."""
    return lambda wildcards, attempt: int((base_min + per_image_min * images_of(wildcards.scene)) * attempt)


def segmentation_config(scene):
    """The scene's segmentation block (a synthetic scene defaults to importing its GT labels)."""
    from semval.semantics.config import scene_segmentation

    synthetic = f"results/{scene}/synthetic" if is_synthetic(scene) else None
    return scene_segmentation(scene_config(scene), synthetic)


def label_source_files(scene):
    """The files a scene's labels come from, so a changed model or mask folder reruns segment:
    the network file (where it can be found; if not, the stage says so in one line) or the
    user's mask folder (a synthetic scene's masks are inside its rendered folder)."""
    from semval.semantics.config import SegmentationConfig
    from semval.semantics.errors import SegmentationError
    from semval.semantics.model_file import locate_model
    from semval.semantics.presets import model_entry_from_config

    seg = SegmentationConfig.from_mapping(segmentation_config(scene))
    if seg.masks is not None:
        return [] if is_synthetic(scene) else [seg.masks]
    try:
        return [str(locate_model(model_entry_from_config(seg.model)))]
    except SegmentationError:
        return []


def segmentation_settings(keys):
    """A param: the scene's segmentation settings among ``keys``, as JSON."""
    return lambda wc: json.dumps(stage_settings("segmentation", segmentation_config(wc.scene), keys), sort_keys=True)


def planned_chunks(scene):
    """The scene's number of segment jobs, planned from its image count before ingest (so that
    `snakemake --until segment` sees every job up front)."""
    from semval.semantics.chunks import chunk_count

    return chunk_count(images_of(scene), segmentation_config(scene))


def segment_chunks(wildcards):
    """Every chunk's table; each stands beside the chunk's folder of label maps."""
    return [f"results/{wildcards.scene}/segmentation/chunk-{i:04d}.parquet"
            for i in range(planned_chunks(wildcards.scene))]


def segment_chunk_dirs(wildcards):
    return [table.removesuffix(".parquet") for table in segment_chunks(wildcards)]


def planned_feature_chunks(scene):
    """The scene's number of extract_features jobs, planned from its image count before ingest."""
    from semval.sfm.features import chunk_count

    return chunk_count(images_of(scene), config["features"]["chunk_size"])


def feature_chunks(wildcards):
    """Every extraction chunk's database (the merge orders the images by name)."""
    chunks = planned_feature_chunks(wildcards.scene)
    return [f"results/{wildcards.scene}/features/chunk-{i:04d}-of-{chunks:04d}.db" for i in range(chunks)]


def block_json(name, keys=None):
    """A config block as JSON for a stage's --options (defaults filled by the schema); with
    ``keys``, only those settings, so that no other key of the block reruns the stage."""
    block = config[name] if keys is None else {key: config[name][key] for key in keys}
    return json.dumps(block, sort_keys=True)


def scored_ground_truth(wildcards):
    if not has_ground_truth(wildcards.scene):
        raise WorkflowError(f"scene '{wildcards.scene}' has no ground truth: nothing to score")
    return ground_truth_input(wildcards)


def run_gt_points(wildcards):
    """The run's GT points table, where the scene has ground truth (the rules' outputs are
    looked up when the DAG is built)."""
    if not has_ground_truth(wildcards.scene):
        return []
    return expand(rules.score_run.output.points, scene=wildcards.scene, run=wildcards.run)


def run_fused(wildcards):
    """The run's fused dense cloud, where the dense rule runs."""
    return expand(rules.dense.output.fused, scene=wildcards.scene, run=wildcards.run) if DENSE else []


def statistics_scoring(wildcards):
    """The run's GT scoring table, where the scene has ground truth."""
    return [f"results/{wildcards.scene}/runs/{wildcards.run}/scoring.parquet"] if has_ground_truth(wildcards.scene) else []


def statistics_mesh(wildcards):
    """The run's mesh table, with meshing.enabled."""
    return expand(rules.mesh.output.table, scene=wildcards.scene, run=wildcards.run) if config["meshing"]["enabled"] else []


def option_of(flag, files):
    """A param: ``FLAG PATH`` for each path the input function ``files`` gives a job. Made from
    the wildcards, not from the input: Snakemake records only such params, and with the input
    trigger off (the workflow profile) an input taken away (ground truth removed, meshing off)
    must still rerun the job."""
    def option(wildcards):
        paths = files(wildcards)
        return " ".join(f"{flag} {path}" for path in ([paths] if isinstance(paths, str) else paths))
    return option


def run_files(scene, name):
    return [f"results/{scene}/runs/{run}/{name}" for run in sorted(RUNS)]


def raw_run_files(wildcards, name):
    """A repaired run's raw run's file ``name`` (none for a mapped run)."""
    raw = RUNS[wildcards.run]["repaired_from"]
    return f"results/{wildcards.scene}/runs/{raw}/{name}" if raw else []


def raw_run_flags(wildcards):
    """--raw-model and --raw-table for a repaired run (its table then says what the repair moved)."""
    if not RUNS[wildcards.run]["repaired_from"]:
        return ""
    return f"--raw-model {raw_run_files(wildcards, 'sparse')} --raw-table {raw_run_files(wildcards, 'registration.parquet')}"


def registration_ground_truth(wildcards):
    """--ground-truth for scenes that have it (the verdict's table then gains the GT columns)."""
    return f"--ground-truth {ground_truth_model(wildcards)}" if has_ground_truth(wildcards.scene) else ""


def user_sources(paths):
    """The paths the user gave (image folder, video, masks, ground truth), not the workflow's
    own outputs under results/."""
    paths = [paths] if isinstance(paths, str) else list(paths)
    return [p for p in paths if not str(p).startswith("results/")]


def source_inputs(paths):
    """A stage's inputs with the user's sources as the files in them, so a changed, added or
    removed file reruns it (a folder's own mtime changes only when a file is added)."""
    paths = [paths] if isinstance(paths, str) else list(paths)
    user = user_sources(paths)
    return [p for p in paths if p not in user] + source_files(user)


def scene_sources(wildcards):
    scene = scene_config(wildcards.scene)
    return [scene[key] for key in ("images", "video") if scene.get(key)]


# Dense MVS (the dense rule) where meshing is on and dense.mode allows: auto asks pycolmap for
# CUDA and, without it, says once that the rule is skipped.
def dense_planned():
    from semval.meshing.dense import has_cuda, skipped_line

    mode = config["dense"]["mode"]
    if not config["meshing"]["enabled"] or mode == "never":
        return False
    if mode == "always" or has_cuda():
        return True
    if workflow.exec_mode == ExecMode.DEFAULT:
        logger.info(skipped_line())
    return False


DENSE = dense_planned()
# The mesh rule's PLY outputs (workflow/rules/meshing.smk), one per stage and mesher.
MESH_FILES = {name: f"results/{{scene}}/runs/{{run}}/mesh/{file}" for name, file in mesh_file_names(DENSE).items()}


def mesh_ground_truth(wildcards):
    """--ground-truth and --ground-truth-mesh where the scene has a GT mesh (synthetic scenes)."""
    if not is_synthetic(wildcards.scene):
        return ""
    folder = f"results/{wildcards.scene}/synthetic"
    return f"--ground-truth {folder}/gt_sparse --ground-truth-mesh {folder}/mesh.ply"
