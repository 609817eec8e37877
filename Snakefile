# semval: validate and correct COLMAP reconstructions with semantic segmentation.
# Usage: snakemake --cores 2 [--configfile config/config.yaml]   (see README.md)

from pathlib import Path

from snakemake.exceptions import WorkflowError
from snakemake.logging import logger
from snakemake.utils import min_version, validate
from snakemake_interface_executor_plugins.settings import ExecMode

from semval.config import config_error
from semval.evaluation.ground_truth import ground_truth_errors

min_version("9.0")


# The default run, only when no --configfile is given (Snakemake would merge the two);
# --config overrides still apply on top of it.
if not workflow.overwrite_configfiles:

    configfile: "config/config.yaml"


# A one-line message naming the bad key first; then Snakemake's validate fills the defaults.
if (problem := config_error(config, Path(workflow.basedir) / "workflow/schemas/config.schema.yaml")):
    raise WorkflowError(problem)
validate(config, "workflow/schemas/config.schema.yaml")

# Ground truth is read now (once per fingerprint of its files: the answers are kept in
# results/.ground-truth-checks), so that a missing or broken one is reported before any job; the
# scene's registration and scoring then stop the run, or with --keep-going only that scene
# (common.smk, ground_truth_input). A job on a cluster node reads this file again: the check
# is the main process's alone.
GROUND_TRUTH_ERRORS = (ground_truth_errors(config, cache=Path("results") / ".ground-truth-checks")
                       if workflow.exec_mode == ExecMode.DEFAULT else {})
for line in GROUND_TRUTH_ERRORS.values():
    logger.error(line)


include: "workflow/rules/common.smk"
include: "workflow/rules/sfm.smk"
include: "workflow/rules/semantics.smk"
include: "workflow/rules/meshing.smk"
include: "workflow/rules/gating.smk"
include: "workflow/rules/registration.smk"
include: "workflow/rules/report.smk"
include: "workflow/rules/evaluation.smk"


rule all:
    default_target: True
    input:
        "results/statistics.parquet",
        "results/report/statistics.md",
        "results/report/statistics.html",
        "results/report/provenance.json",
        EVALUATION_TARGETS,
        [f for scene in SCENES for f in run_files(scene, "points_all.ply")],


# Under --keep-going, what the jobs needing a ground truth that failed the check wait on.
rule ground_truth_error:
    output:
        "results/{scene}/ground_truth.error",  # never written: the job reports the check's line
    wildcard_constraints:
        scene=alternatives(GROUND_TRUTH_ERRORS),
    params:
        line=lambda wc: GROUND_TRUTH_ERRORS[wc.scene],
    log:
        "results/{scene}/logs/ground_truth.log",
    localrule: True
    conda:
        "envs/semval.yaml"
    shell:
        "echo error: {params.line:q} | tee {log} >&2; exit 1"
