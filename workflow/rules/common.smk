# Helpers shared by the rules: scenes, runs, the Python that runs the stages, resources.

import functools
import json
import sys

from snakemake_interface_executor_plugins.settings import DeploymentMethod

from semval.ingest import image_count_hint
from semval.sfm import run_id

SCENES = sorted(config["scenes"])
RUNS = {
    run_id(mapper, seed, gating): {"mapper": mapper, "seed": seed, "gating": gating}
    for mapper in config["runs"]["mappers"]
    for seed in config["runs"]["seeds"]
    for gating in config["runs"]["gating"]
}

# With --sdm conda every rule runs in envs/semval.yaml, so `python` is that env's; otherwise
# the interpreter running Snakemake (the project's .venv) runs the stages too.
PYTHON = (
    "python"
    if DeploymentMethod.CONDA in workflow.deployment_settings.deployment_method
    else sys.executable
)
STAGE = f"{PYTHON} -m semval"
CONDA_ENV = "../../envs/semval.yaml"


wildcard_constraints:
    scene="|".join(SCENES) if SCENES else "none",
    run="|".join(RUNS) if RUNS else "none",


def run_database(wildcards):
    """The database a run maps: the scene's, or its semantically gated copy."""
    gated = RUNS[wildcards.run]["gating"] == "semantic"
    return f"results/{wildcards.scene}/database{'-semantic' if gated else ''}.db"


def scene_config(scene):
    return config["scenes"][scene]


def scene_json(wildcards):
    return json.dumps(scene_config(wildcards.scene), sort_keys=True)


def is_synthetic(scene):
    return "synthetic" in scene_config(scene)


def synthetic_dir(wildcards):
    """The rendered square, an input only of synthetic scenes."""
    return f"results/{wildcards.scene}/synthetic" if is_synthetic(wildcards.scene) else []


def has_ground_truth(scene):
    return bool(is_synthetic(scene) or scene_config(scene).get("ground_truth"))


def ground_truth_input(wildcards):
    """What the scene's ground truth is read from: the rendered square, or the configured model."""
    if is_synthetic(wildcards.scene):
        return f"results/{wildcards.scene}/synthetic"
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
    from semval.labels import scene_segmentation

    synthetic = f"results/{scene}/synthetic" if is_synthetic(scene) else None
    return scene_segmentation(scene_config(scene), synthetic)


def segmentation_json(wildcards):
    return json.dumps(segmentation_config(wildcards.scene), sort_keys=True)


def planned_chunks(scene):
    """The scene's number of segment jobs, planned from its image count before ingest (so that
    `snakemake --until segment` sees every job up front)."""
    from semval.labels import chunk_count

    return chunk_count(images_of(scene), segmentation_config(scene))


def segment_chunks(wildcards):
    return [f"results/{wildcards.scene}/segmentation/chunk-{i:04d}.parquet"
            for i in range(planned_chunks(wildcards.scene))]
