# Per-run statistics, provenance, and the aggregated tables of every scene and run.


rule statistics:
    input:
        model="results/{scene}/runs/{run}/sparse",
        result="results/{scene}/runs/{run}/reconstruction.json",
        stages=rules.validate.output.rows,
        registration=rules.registration.output.table,
        scoring=statistics_scoring,
        mesh=statistics_mesh,
    output:
        "results/{scene}/runs/{run}/statistics.parquet",
    params:
        scoring=option_of("--scoring", statistics_scoring),
        mesh=option_of("--mesh", statistics_mesh),
        gating=lambda wc: RUNS[wc.run]["gating"],
    log:
        "results/{scene}/logs/statistics-{run}.log",
    benchmark:
        "results/{scene}/benchmarks/statistics-{run}.tsv"
    threads: 1
    resources:
        mem_mb=scaled_mem(1000, 2),
        runtime=10,
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} statistics --scene {wildcards.scene:q} --run {wildcards.run}"
        " --model {input.model} --result {input.result} --output {output} {params.scoring} {params.mesh}"
        " --gating {params.gating} --registration {input.registration} {input.stages}"


rule provenance:
    input:
        # the model files and mask folders whose sha256 it records (a synthetic scene's masks
        # are in its rendered folder)
        sources=lambda wc: [f for scene in SCENES for f in label_source_files(scene)],
        synthetic=[f"results/{scene}/synthetic" for scene in SCENES if is_synthetic(scene)],
    output:
        "results/report/provenance.json",
    params:
        config=lambda wc: json.dumps(config, sort_keys=True, default=str),
    log:
        "results/logs/provenance.log",
    benchmark:
        "results/benchmarks/provenance.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} provenance --config {params.config:q} --results results --output {output}"


STATISTICS_TABLES = expand("results/{scene}/runs/{run}/statistics.parquet", scene=SCENES, run=sorted(RUNS))


rule aggregate:
    input:
        tables=STATISTICS_TABLES,
        provenance=rules.provenance.output,
    output:
        table="results/statistics.parquet",
        markdown="results/report/statistics.md",
        html="results/report/statistics.html",
    params:
        inputs=STATISTICS_TABLES,  # a run or scene taken out reruns it (the input trigger is off: profiles/default)
    log:
        "results/logs/aggregate.log",
    benchmark:
        "results/benchmarks/aggregate.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} aggregate --output {output.table} --markdown {output.markdown}"
        " --html {output.html} --provenance {input.provenance} {input.tables}"
