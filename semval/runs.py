"""Run names, built and read in one place: the rule files (common.smk) make the config's
runs with them, and the report and benchmarks read them back. A light module: Snakemake
imports it while it builds the DAG.

``{mapper}-seed{N}`` is a mapped run; ``-semantic`` marks one mapped on the semantically
gated database; ``-repaired`` the repaired variant of a run (made by the repair rule)."""

from __future__ import annotations

REPAIRED = "-repaired"


def run_id(mapper: str, seed: int, gating: str | None = None) -> str:
    """The run id of the config's ``runs`` grid, e.g. ``incremental-seed0``."""
    return f"{mapper}-seed{seed}" + (f"-{gating}" if gating and gating != "none" else "")


def repaired_run(run: str) -> str:
    return run + REPAIRED


def is_repaired(run: str) -> bool:
    return run.endswith(REPAIRED)


def base_run(run: str) -> str:
    """The run a repaired run was made from (a mapped run is its own)."""
    return run.removesuffix(REPAIRED)


def run_sort_key(run: str) -> tuple[str, bool]:
    """Sort key: runs by name, each repaired run right after its own."""
    return base_run(run), is_repaired(run)


def gated_twin(run: str, gating: str = "semantic") -> str:
    """The run of the same mapper and seed on the gated database (repaired if ``run`` is)."""
    return f"{base_run(run)}-{gating}" + (REPAIRED if is_repaired(run) else "")


def runs_grid(runs: dict) -> dict[str, dict]:
    """Run id -> its spec (mapper, seed, gating, repaired_from) for the config's ``runs``
    block: every mapper x seed x gating, and with ``repair`` each one's repaired run."""
    mapped = {run_id(mapper, seed, gating): {"mapper": mapper, "seed": seed, "gating": gating, "repaired_from": None}
              for mapper in runs["mappers"] for seed in runs["seeds"] for gating in runs["gating"]}
    repaired = {repaired_run(run): {**spec, "repaired_from": run} for run, spec in mapped.items()}
    return {**mapped, **(repaired if runs["repair"] else {})}
