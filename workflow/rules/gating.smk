# Semantic match gating: a gated copy of the scene's database, a run variant of mapping
# (runs.gating: [none, semantic]; gated runs map database-semantic.db, see semval/gating.py).


def gating_config():
    """The config's `gating:` block (defaults filled by the schema)."""
    return config["gating"]


rule gate:
    input:
        database="results/{scene}/database.db",
        labels="results/{scene}/class_fractions.parquet",  # the label PNGs exist once it is built
    output:
        database="results/{scene}/database-semantic.db",
        stats="results/{scene}/gating.parquet",
        pairs="results/{scene}/gating_pairs.parquet",
    params:
        segmentation=segmentation_json,
        mode=lambda wc: gating_config()["mode"],
        min_inliers=lambda wc: (
            f"--min-num-inliers {int(gating_config()['min_num_inliers'])}"
            if gating_config()["min_num_inliers"] is not None else ""
        ),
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
        "{PYTHON} -m semval.gating --log {log} --scene {wildcards.scene:q}"
        " --database {input.database} --labels results/{wildcards.scene}/labels"
        " --segmentation {params.segmentation:q} --mode {params.mode} {params.min_inliers}"
        " --output {output.database} --stats {output.stats} --pairs {output.pairs}"
