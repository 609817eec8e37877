# A Poisson and a Delaunay surface of every run's raw and validated points, scored against the
# rays and, on synthetic scenes, the GT mesh (include after semantics.smk; meshing.enabled).


rule mesh:
    input:
        model="results/{scene}/runs/{run}/sparse",
        observations=rules.validate.output.observations,
        synthetic=synthetic_dir,
    output:
        **MESH_FILES,
        table="results/{scene}/runs/{run}/mesh.parquet",
    params:
        output_dir=lambda wc, output: str(Path(output.table).parent / "mesh"),
        ground_truth=mesh_ground_truth,
        options=block_json("meshing"),
        evaluation=block_json("evaluation", ["threshold_fraction"]),
    log:
        "results/{scene}/logs/mesh-{run}.log",
    benchmark:
        "results/{scene}/benchmarks/mesh-{run}.tsv"
    threads: 1
    resources:
        mem_mb=scaled_mem(1500, 10),
        runtime=scaled_runtime(5, 0.02),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} mesh --scene {wildcards.scene:q} --run {wildcards.run}"
        " --model {input.model} --observations {input.observations} {params.ground_truth}"
        " --output-dir {params.output_dir} --table {output.table}"
        " --options {params.options:q} --evaluation {params.evaluation:q}"
