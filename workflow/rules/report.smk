# Per-run statistics and the aggregated tables of every scene and run.


rule statistics:
    input:
        model="results/{scene}/runs/{run}/sparse",
        result="results/{scene}/runs/{run}/reconstruction.json",
        stages="results/{scene}/runs/{run}/validation.parquet",
        scoring=lambda wc: f"results/{wc.scene}/runs/{wc.run}/scoring.parquet" if has_ground_truth(wc.scene) else [],
    output:
        "results/{scene}/runs/{run}/statistics.parquet",
    params:
        scoring=lambda wc, input: f"--scoring {input.scoring}" if input.scoring else "",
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
        "{STAGE} --log {log} statistics --scene {wildcards.scene:q} --run {wildcards.run}"
        " --model {input.model} --result {input.result} --output {output} {params.scoring}"
        " --gating {params.gating} {input.stages}"


rule aggregate:
    input:
        expand("results/{scene}/runs/{run}/statistics.parquet", scene=SCENES, run=sorted(RUNS)),
    output:
        table="results/statistics.parquet",
        markdown="results/report/statistics.md",
        html="results/report/statistics.html",
        provenance="results/report/provenance.json",
    params:
        config=lambda wc: json.dumps(config, sort_keys=True, default=str),
    log:
        main="results/logs/aggregate.log",
        provenance="results/logs/provenance.log",
    benchmark:
        "results/benchmarks/aggregate.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        CONDA_ENV
    shell:
        "{PYTHON} -m semval.provenance --log {log.provenance} --config {params.config:q}"
        " --output {output.provenance} && "
        "{STAGE} --log {log.main} aggregate --output {output.table} --markdown {output.markdown}"
        " --html {output.html} {input}"
