# The registration verdict of every run (which images a fold mis-registered) and, with
# runs.repair, the repaired run {run}-repaired: refined (or else re-mapped) without the pairs
# the verdict blames.


# the registration keys the capture order reads (semval.registration.order.OrderOptions)
ORDER_KEYS = [field.name for field in dataclasses.fields(OrderOptions)]


rule capture_order:
    input:
        database=rules.features.output.database,
        images=rules.ingest.output.images,
    output:
        order="results/{scene}/capture_order.json",
    params:
        # only what the decision reads, so that no other scene setting reruns it
        source=lambda wc: next(key for key in ("video", "synthetic", "images") if key in scene_config(wc.scene)),
        matching=lambda wc: scene_config(wc.scene)["matching"],
        order=lambda wc: scene_config(wc.scene)["order"],
        options=block_json("registration", ORDER_KEYS),
    log:
        "results/{scene}/logs/capture_order.log",
    benchmark:
        "results/{scene}/benchmarks/capture_order.tsv"
    threads: 1
    resources:
        mem_mb=scaled_mem(500, 2),
        runtime=scaled_runtime(2, 0.005),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} capture-order --scene {wildcards.scene:q} --source {params.source}"
        " --matching {params.matching} --order {params.order} --database {input.database} --images {input.images} --options {params.options:q}"
        " --output {output.order}"


rule registration:
    input:
        database=run_database,
        capture_order=rules.capture_order.output.order,
        model="results/{scene}/runs/{run}/sparse",
        reprojection=rules.validate.output.reprojection_images,
        observations=rules.validate.output.observations,
        ground_truth=lambda wc: source_inputs(ground_truth_input(wc)) if has_ground_truth(wc.scene) else [],
        # a repaired run's raw run: how far the repair moved each image
        raw_model=lambda wc: raw_run_files(wc, "sparse"),
        raw_table=lambda wc: raw_run_files(wc, "registration.parquet"),
    output:
        table="results/{scene}/runs/{run}/registration.parquet",
        pairs="results/{scene}/runs/{run}/registration_pairs.parquet",
        groups="results/{scene}/runs/{run}/registration.json",
    params:
        options=block_json("registration"),
        evaluation=block_json("evaluation", ["threshold_fraction"]),
        ground_truth=registration_ground_truth,
        ground_truth_files=lambda wc: source_fingerprint(user_sources(ground_truth_input(wc))),
        raw_run=raw_run_flags,
    log:
        "results/{scene}/logs/registration-{run}.log",
    benchmark:
        "results/{scene}/benchmarks/registration-{run}.tsv"
    threads: 1
    resources:
        mem_mb=scaled_mem(1500, 10),
        runtime=scaled_runtime(5, 0.02),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} registration --scene {wildcards.scene:q} --run {wildcards.run}"
        " --database {input.database} --model {input.model} --reprojection {input.reprojection}"
        " --observations {input.observations} {params.ground_truth} --capture-order {input.capture_order}"
        " {params.raw_run}"
        " --options {params.options:q}"
        " --evaluation {params.evaluation:q} --table {output.table} --pairs {output.pairs}"
        " --groups {output.groups}"


rule repair:
    input:
        database=lambda wc: database_of(wc.scene, wc.base),
        images=rules.ingest.output.images,
        model="results/{scene}/runs/{base}/sparse",
        result="results/{scene}/runs/{base}/reconstruction.json",
        registration="results/{scene}/runs/{base}/registration.parquet",
        pairs="results/{scene}/runs/{base}/registration_pairs.parquet",
        groups="results/{scene}/runs/{base}/registration.json",
        capture_order=rules.capture_order.output.order,
    output:
        model=directory("results/{scene}/runs/{base}-repaired/sparse"),
        result="results/{scene}/runs/{base}-repaired/reconstruction.json",
        table="results/{scene}/runs/{base}-repaired/repair.parquet",
        database="results/{scene}/runs/{base}-repaired/database.db",
    wildcard_constraints:
        base=alternatives(MAPPED_RUNS),
    params:
        options=block_json("registration"),
        mapping=lambda wc: block_json("mapping", MAPPER_KEYS[RUNS[wc.base]["mapper"]]),
        repair=block_json("repair"),
    log:
        "results/{scene}/logs/repair-{base}.log",
    benchmark:
        "results/{scene}/benchmarks/repair-{base}.tsv"
    threads: config["threads"]["mapping"]
    resources:
        mem_mb=scaled_mem(4000, 8),
        runtime=scaled_runtime(10, 0.5),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} repair --database {input.database} --images {input.images}"
        " --model {input.model} --result {input.result} --registration {input.registration}"
        " --pairs {input.pairs} --groups {input.groups} --capture-order {input.capture_order}"
        " --options {params.options:q}"
        " --output {output.model} --output-result {output.result} --table {output.table}"
        " --output-database {output.database} --threads {threads} --mapping {params.mapping:q}"
        " --repair {params.repair:q}"
