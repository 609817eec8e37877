# Semantic match gating: a gated copy of the scene's database, a run variant of mapping
# (runs.gating: [none, semantic]; gated runs map database-semantic.db, see semval/sfm/gating.py).


rule gate:
    input:
        database="results/{scene}/database.db",
        labels=rules.class_fractions.output.labels,
    output:
        database="results/{scene}/database-semantic.db",
        stats="results/{scene}/gating.parquet",
        pairs="results/{scene}/gating_pairs.parquet",
    params:
        segmentation=segmentation_settings(LABEL_SPACE_KEYS),
        options=block_json("gating"),
    log:
        "results/{scene}/logs/gate.log",
    benchmark:
        "results/{scene}/benchmarks/gate.tsv"
    threads: 1
    resources:
        mem_mb=scaled_mem(1000, 4),
        runtime=scaled_runtime(5, 0.01),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} gate --scene {wildcards.scene:q} --database {input.database}"
        " --labels {input.labels} --segmentation {params.segmentation:q} --options {params.options:q}"
        " --output {output.database} --stats {output.stats} --pairs {output.pairs}"
