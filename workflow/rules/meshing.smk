# A Poisson and a Delaunay surface of every run's raw and validated points (and, where the dense
# rule runs, its fused cloud), scored against the rays and, on synthetic scenes, the GT mesh
# (include after semantics.smk; meshing.enabled, dense.mode).


rule dense:
    input:
        # the validated model: the run's poses, with fewer wrong points to set depth ranges
        model=rules.validate.output.validated,
        images=rules.ingest.output.images,
    output:
        workspace=directory("results/{scene}/runs/{run}/dense"),
        fused=directory("results/{scene}/runs/{run}/fused"),
    params:
        options=block_json("dense", ["max_image_size", "geom_consistency"]),
    log:
        "results/{scene}/logs/dense-{run}.log",
    benchmark:
        "results/{scene}/benchmarks/dense-{run}.tsv"
    threads: 1
    resources:
        gpu=1,
        mem_mb=scaled_mem(4000, 40),
        runtime=scaled_runtime(10, 0.5),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} dense --model {input.model} --images {input.images}"
        " --workspace {output.workspace} --fused {output.fused} --options {params.options:q}"


rule mesh:
    input:
        model="results/{scene}/runs/{run}/sparse",
        observations=rules.validate.output.observations,
        synthetic=synthetic_dir,
        fused=run_fused,
    output:
        **MESH_FILES,
        table="results/{scene}/runs/{run}/mesh.parquet",
    params:
        output_dir=lambda wc, output: str(Path(output.table).parent / "mesh"),
        ground_truth=mesh_ground_truth,
        fused=option_of("--fused", run_fused),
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
        " --model {input.model} --observations {input.observations} {params.ground_truth} {params.fused}"
        " --output-dir {params.output_dir} --table {output.table}"
        " --options {params.options:q} --evaluation {params.evaluation:q}"
