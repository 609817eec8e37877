# Segmentation in chunks of images (not one job per image), then validation per run and each
# run's points_all.ply (every raw point with its stage and GT fields).


rule segment:
    input:
        images=rules.ingest.output.images,
        manifest=rules.ingest.output.manifest,
        synthetic=synthetic_dir,
        label_source=lambda wc: source_inputs(label_source_files(wc.scene)),
    output:
        table="results/{scene}/segmentation/chunk-{chunk}.parquet",
        maps=directory("results/{scene}/segmentation/chunk-{chunk}"),
    wildcard_constraints:
        chunk=r"\d{4}",
    params:
        label_source=lambda wc: source_fingerprint(user_sources(label_source_files(wc.scene))),
        segmentation=segmentation_settings(LABELLING_KEYS),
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
        "semval --log {log} segment --segmentation {params.segmentation:q} --images {input.images}"
        " --manifest {input.manifest} --chunk {params.chunk} --chunks {params.chunks}"
        " --output-dir {output.maps} --output {output.table} --threads {threads}"


rule class_fractions:
    input:
        tables=segment_chunks,
        maps=segment_chunk_dirs,
    output:
        table="results/{scene}/class_fractions.parquet",
        labels=directory("results/{scene}/labels"),
        confidence=directory("results/{scene}/confidence"),
        labels_vis=directory("results/{scene}/labels_vis"),
    log:
        "results/{scene}/logs/class_fractions.log",
    benchmark:
        "results/{scene}/benchmarks/class_fractions.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} class-fractions --output {output.table} --labels {output.labels}"
        " --confidence {output.confidence} --labels-vis {output.labels_vis} {input.tables}"


rule validate:
    input:
        model="results/{scene}/runs/{run}/sparse",
        result="results/{scene}/runs/{run}/reconstruction.json",
        labels=rules.class_fractions.output.labels,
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
        segmentation=segmentation_settings(LABEL_SPACE_KEYS),
        options=block_json("validation"),
        outputs=lambda wc, output: " ".join(
            f"--{name.replace('_', '-')} {path}" for name, path in output.items()),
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
        "semval --log {log} validate --scene {wildcards.scene:q} --run {wildcards.run}"
        " --model {input.model} --result {input.result} --labels {input.labels}"
        " --segmentation {params.segmentation:q} --options {params.options:q} {params.outputs}"


rule points_all:
    input:
        model="results/{scene}/runs/{run}/sparse",
        observations=rules.validate.output.observations,
        gt_points=run_gt_points,
    output:
        "results/{scene}/runs/{run}/points_all.ply",
    params:
        gt_points=option_of("--gt-points", run_gt_points),
    log:
        "results/{scene}/logs/points_all-{run}.log",
    benchmark:
        "results/{scene}/benchmarks/points_all-{run}.tsv"
    threads: 1
    resources:
        mem_mb=scaled_mem(1000, 5),
        runtime=scaled_runtime(5, 0.01),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} points-all --model {input.model} --observations {input.observations}"
        " {params.gt_points} --output {output}"
