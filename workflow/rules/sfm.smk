# Ingest, features + matching (shared by all runs of a scene), one mapping job per run.


rule synthesize:
    output:
        directory("results/{scene}/synthetic"),
    params:
        options=lambda wc: json.dumps(scene_config(wc.scene)["synthetic"], sort_keys=True),
    log:
        "results/{scene}/logs/synthesize.log",
    benchmark:
        "results/{scene}/benchmarks/synthesize.tsv"
    threads: 2
    resources:
        mem_mb=scaled_mem(2000, 5),
        runtime=scaled_runtime(5, 0.05),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} synthesize --options {params.options:q} --output {output}"


rule ingest:
    input:
        synthetic=synthetic_dir,
        sources=lambda wc: source_inputs(scene_sources(wc)),
    output:
        images=directory("results/{scene}/images"),
        manifest="results/{scene}/manifest.csv",
    params:
        # names, sizes and mtimes of the source files: a file replaced by an older copy reruns too
        sources=lambda wc: source_fingerprint(scene_sources(wc)),
        scene_config=scene_settings(source_keys),
        synthetic=option_of("--synthetic", synthetic_dir),
    log:
        "results/{scene}/logs/ingest.log",
    benchmark:
        "results/{scene}/benchmarks/ingest.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=scaled_runtime(5, 0.02),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} ingest --scene {wildcards.scene:q} --scene-config {params.scene_config:q}"
        " --images {output.images} --manifest {output.manifest} {params.synthetic}"


rule extract_features:
    input:
        images=rules.ingest.output.images,
        manifest=rules.ingest.output.manifest,
    output:
        # merged into database.db by the features job, then removed; named by the chunking,
        # so that another features.chunk_size plans chunks of its own, not a rerun of these
        database=temp("results/{scene}/features/chunk-{chunk}-of-{chunks}.db"),
    wildcard_constraints:
        chunk=r"\d{4}",
        chunks=r"\d{4}",
    params:
        scene_config=scene_settings(EXTRACTION_KEYS),
        chunk=lambda wc: int(wc.chunk),
        chunks=lambda wc: int(wc.chunks),
    log:
        "results/{scene}/logs/extract_features-{chunk}-of-{chunks}.log",
    benchmark:
        "results/{scene}/benchmarks/extract_features-{chunk}-of-{chunks}.tsv"
    threads: 1
    resources:
        mem_mb=lambda wc, attempt: 2000 * attempt,
        runtime=lambda wc, attempt: int((5 + 0.25 * config["features"]["chunk_size"]) * attempt),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} extract-features --scene-config {params.scene_config:q} --images {input.images}"
        " --manifest {input.manifest} --chunk {params.chunk} --chunks {params.chunks} --output {output.database}"


rule features:
    input:
        chunks=feature_chunks,
    output:
        database="results/{scene}/database.db",
        summary="results/{scene}/features.json",
    params:
        scene_config=scene_settings(features_keys),
    log:
        "results/{scene}/logs/features.log",
    benchmark:
        "results/{scene}/benchmarks/features.tsv"
    threads: config["threads"]["features"]
    resources:
        mem_mb=scaled_mem(3000, 4),
        runtime=scaled_runtime(10, 0.3),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} features --scene {wildcards.scene:q} --scene-config {params.scene_config:q}"
        " --chunks {input.chunks} --database {output.database} --summary {output.summary} --threads {threads}"


rule reconstruct:
    wildcard_constraints:
        run=alternatives(MAPPED_RUNS),
    input:
        database=run_database,
        images=rules.ingest.output.images,
    output:
        model=directory("results/{scene}/runs/{run}/sparse"),
        result="results/{scene}/runs/{run}/reconstruction.json",
    params:
        mapper=lambda wc: RUNS[wc.run]["mapper"],
        seed=lambda wc: RUNS[wc.run]["seed"],
        # only the keys the run's mapper reads, so that another mapper's setting reruns nothing
        options=lambda wc: block_json("mapping", MAPPER_KEYS[RUNS[wc.run]["mapper"]]),
    log:
        "results/{scene}/logs/reconstruct-{run}.log",
    benchmark:
        "results/{scene}/benchmarks/reconstruct-{run}.tsv"
    threads: config["threads"]["mapping"]
    resources:
        mem_mb=scaled_mem(4000, 8),
        runtime=scaled_runtime(10, 0.5),
    conda:
        CONDA_ENV
    shell:
        "semval --log {log} reconstruct --database {input.database} --images {input.images}"
        " --output {output.model} --result {output.result} --mapper {params.mapper}"
        " --seed {params.seed} --threads {threads} --options {params.options:q}"
