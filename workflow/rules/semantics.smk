# Segmentation in chunks of images (not one job per image), then validation per run.


rule segment:
    input:
        images="results/{scene}/images",
        manifest="results/{scene}/manifest.csv",
        synthetic=synthetic_dir,
    output:
        "results/{scene}/segmentation/chunk-{chunk}.parquet",
    wildcard_constraints:
        chunk=r"\d{4}",
    params:
        segmentation=segmentation_json,
        chunk=lambda wc: int(wc.chunk),
        chunks=lambda wc: planned_chunks(wc.scene),
    log:
        "results/{scene}/logs/segment-{chunk}.log",
    benchmark:
        "results/{scene}/benchmarks/segment-{chunk}.tsv"
    threads: config["threads"]["segmentation"]
    resources:
        mem_mb=3000,
        runtime=30,
    conda:
        CONDA_ENV
    shell:
        "{STAGE} --log {log} segment --segmentation {params.segmentation:q} --images {input.images}"
        " --manifest {input.manifest} --chunk {params.chunk} --chunks {params.chunks} --scene-dir results/{wildcards.scene}"
        " --output {output} --threads {threads}"


rule class_fractions:
    input:
        segment_chunks,
    output:
        "results/{scene}/class_fractions.parquet",
    log:
        "results/{scene}/logs/class_fractions.log",
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        CONDA_ENV
    shell:
        "{STAGE} --log {log} class-fractions --output {output} {input}"


rule validate:
    input:
        model="results/{scene}/runs/{run}/sparse",
        result="results/{scene}/runs/{run}/reconstruction.json",
        labels="results/{scene}/class_fractions.parquet",
    output:
        observations="results/{scene}/runs/{run}/observations.parquet",
        csv="results/{scene}/runs/{run}/labelled_points.csv",
        consistent=directory("results/{scene}/runs/{run}/consistent"),
        static=directory("results/{scene}/runs/{run}/static"),
        unoccluded=directory("results/{scene}/runs/{run}/unoccluded"),
        validated=directory("results/{scene}/runs/{run}/validated"),
        surfaces="results/{scene}/runs/{run}/surfaces.ply",
        ply_occluded="results/{scene}/runs/{run}/points_occluded.ply",
        reprojection_images="results/{scene}/runs/{run}/reprojection_images.parquet",
        reprojection_points="results/{scene}/runs/{run}/reprojection_points.parquet",
        rows="results/{scene}/runs/{run}/validation.parquet",
        ply_raw="results/{scene}/runs/{run}/points_raw.ply",
        ply_validated="results/{scene}/runs/{run}/points_validated.ply",
    params:
        segmentation=segmentation_json,
        min_track_length=config["validation"]["min_track_length"],
        tolerance=config["validation"]["occlusion_tolerance_fraction"],
        point_threshold=config["validation"]["reprojection_point_threshold"],
        outlier_z=config["validation"]["outlier_z"],
        cell=config["validation"]["surface_cell_fraction"],
        min_fraction=("--any-occluded-observation"
                      if config["validation"]["occlusion_min_fraction"] is None
                      else f"--occlusion-min-fraction {config['validation']['occlusion_min_fraction']}"),
    log:
        "results/{scene}/logs/validate-{run}.log",
    benchmark:
        "results/{scene}/benchmarks/validate-{run}.tsv"
    threads: config["threads"]["validation"]
    resources:
        mem_mb=scaled_mem(2000, 10),
        runtime=scaled_runtime(5, 0.02),
    conda:
        CONDA_ENV
    shell:
        "{STAGE} --log {log} validate --scene {wildcards.scene:q} --run {wildcards.run}"
        " --model {input.model} --result {input.result} --labels results/{wildcards.scene}/labels"
        " --segmentation {params.segmentation:q} --run-dir results/{wildcards.scene}/runs/{wildcards.run}"
        " --min-track-length {params.min_track_length} --occlusion-tolerance-fraction {params.tolerance}"
        " --reprojection-point-threshold {params.point_threshold} --outlier-z {params.outlier_z}"
        " {params.min_fraction} --surface-cell-fraction {params.cell}"
