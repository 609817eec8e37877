# Ground-truth scoring per run, comparison and ranking of a scene's runs, the HTML report.
# (include after common.smk, semantics.smk and report.smk; targets: EVALUATION_TARGETS)


GT_SCENES = [scene for scene in SCENES if has_ground_truth(scene)]
EVALUATION_TARGETS = ["results/report/index.html"]


rule score_run:
    input:
        model="results/{scene}/runs/{run}/sparse",
        observations=rules.validate.output.observations,
        stages=rules.validate.output.rows,
        ground_truth=lambda wc: source_inputs(scored_ground_truth(wc)),
    output:
        table="results/{scene}/runs/{run}/scoring.parquet",
        points="results/{scene}/runs/{run}/gt_points.parquet",
    params:
        ground_truth=ground_truth_model,
        ground_truth_files=lambda wc: source_fingerprint(user_sources(scored_ground_truth(wc))),
        options=block_json("evaluation", ["threshold_fraction", "max_reprojection_error"]),
    log:
        "results/{scene}/logs/score-{run}.log",
    benchmark:
        "results/{scene}/benchmarks/score-{run}.tsv"
    threads: 1
    resources:
        mem_mb=scaled_mem(1500, 10),
        runtime=scaled_runtime(5, 0.02),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} score --scene {wildcards.scene:q} --run {wildcards.run}"
        " --model {input.model} --observations {input.observations}"
        " --ground-truth {params.ground_truth:q} --output {output.table} --points {output.points}"
        " --options {params.options:q}"


rule compare_runs:
    input:
        models=lambda wc: run_files(wc.scene, "sparse"),
        statistics=lambda wc: run_files(wc.scene, "statistics.parquet"),
        manifest="results/{scene}/manifest.csv",
    output:
        pairs="results/{scene}/comparison/pairs.parquet",
        ranking="results/{scene}/comparison/ranking.parquet",
    params:
        runs=lambda wc: " ".join(f"--run {run} results/{wc.scene}/runs/{run}/sparse" for run in sorted(RUNS)),
        options=block_json("evaluation"),
    log:
        "results/{scene}/logs/compare_runs.log",
    benchmark:
        "results/{scene}/benchmarks/compare_runs.tsv"
    threads: 1
    resources:
        mem_mb=lambda wc, attempt: int((1000 + 0.25 * images_of(wc.scene) * len(RUNS)) * attempt),
        runtime=lambda wc, attempt: int((5 + 0.005 * images_of(wc.scene) * len(RUNS)) * attempt),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} compare --scene {wildcards.scene:q} {params.runs}"
        " --manifest {input.manifest} --pairs {output.pairs} --ranking {output.ranking}"
        " --options {params.options:q} {input.statistics}"


# What the report reads, by scene and run (semval.report.inputs): the rule's inputs are these
# files and the statistics and provenance tables, and the report is handed this manifest.
REPORT_MANIFEST = {
    scene: scene_inputs("results", scene, sorted(RUNS), ground_truth=scene in GT_SCENES,
                        gating="semantic" in config["runs"]["gating"], synthetic=is_synthetic(scene),
                        meshes=mesh_file_names(DENSE) if config["meshing"]["enabled"] else None)
    for scene in SCENES
}
REPORT_INPUTS = dict(
    statistics=rules.aggregate.output.table,
    provenance=rules.provenance.output,
    **grouped(REPORT_MANIFEST),
)


rule report:
    input:
        **REPORT_INPUTS,
    output:
        html="results/report/index.html",
        figures=report(
            directory("results/report/figures"),
            patterns=["{scene}/{name}.png"],
            caption="../report/figures.rst",
            category="Figures",
            subcategory="{scene}",
            labels={"scene": "{scene}", "figure": "{name}"},
        ),
    params:
        manifest=json.dumps(REPORT_MANIFEST, sort_keys=True),
    log:
        "results/logs/report.log",
    benchmark:
        "results/benchmarks/report.tsv"
    threads: 1
    resources:
        mem_mb=lambda wc, attempt: int((2000 + sum(images_of(s) for s in SCENES)) * attempt),
        runtime=lambda wc, attempt: int((10 + 0.01 * sum(images_of(s) for s in SCENES) * len(RUNS)) * attempt),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} report --inputs {params.manifest:q} --statistics {input.statistics}"
        " --provenance {input.provenance} --output {output.html} --figures {output.figures}"
