# semval: validate and correct COLMAP reconstructions with semantic segmentation.
# Usage: snakemake --cores 2 [--configfile config/config.yaml]   (see README.md)

from pathlib import Path

from snakemake.exceptions import WorkflowError
from snakemake.utils import min_version, validate

from semval.config import config_error

min_version("9.0")


# The default run, only when no --configfile is given (Snakemake would merge the two);
# --config overrides still apply on top of it.
if not workflow.overwrite_configfiles:

    configfile: "config/config.yaml"


# A one-line message naming the bad key first; then Snakemake's validate fills the defaults.
if (problem := config_error(config, Path(workflow.basedir) / "workflow/schemas/config.schema.yaml")):
    raise WorkflowError(problem)
validate(config, "workflow/schemas/config.schema.yaml")


include: "workflow/rules/common.smk"
include: "workflow/rules/sfm.smk"
include: "workflow/rules/semantics.smk"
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
