"""Workflow benchmarks: per-stage wall time of the demo scene, and the DAG cost at cluster scale.

1. Runs the workflow on config/config.yaml in a scratch directory (or reads an existing
   results folder with --results) and prints each job's wall time, max RSS and CPU time from
   Snakemake's benchmark files.
2. Generates a config of 1,000 images x 8 runs and times `snakemake -n` on it (target
   <= 15 s), printing the number of jobs per rule (no per-image jobs).

Usage: .venv/bin/python bench/bench_workflow.py [--results DIR] [--skip-demo]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd
import yaml

ROOT = Path(__file__).resolve().parents[1]
SNAKEMAKE = [sys.executable, "-m", "snakemake", "-s", str(ROOT / "Snakefile")]


def stage_times(results: Path) -> pd.DataFrame:
    rows = []
    for tsv in sorted(results.rglob("benchmarks/*.tsv")):
        bench = pd.read_csv(tsv, sep="\t")
        rows.append({"job": f"{tsv.parent.parent.name}/{tsv.stem}", "wall_s": float(bench.s.iloc[0]),
                     "max_rss_mb": float(bench.max_rss.iloc[0]) if "max_rss" in bench else float("nan"),
                     "cpu_s": float(bench.cpu_time.iloc[0]) if "cpu_time" in bench else float("nan")})
    return pd.DataFrame(rows)


def run_demo(workdir: Path, cores: int) -> float:
    started = time.perf_counter()
    subprocess.run([*SNAKEMAKE, "--directory", str(workdir), "--configfile",
                    str(ROOT / "config" / "config.yaml"), "--cores", str(cores), "--quiet"], check=True)
    return time.perf_counter() - started


def write_scale_config(workdir: Path, images: int, seeds: int) -> Path:
    """A config of one scene of ``images`` (empty) files with 2 mappers x ``seeds`` seeds."""
    folder = workdir / "many_images"
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(images):
        (folder / f"img_{i:05d}.jpg").write_bytes(b"")  # a dry run never opens them
    config = workdir / "config.yaml"
    config.write_text(yaml.safe_dump({
        "scenes": {"big": {"images": str(folder), "matching": "sequential"}},
        "runs": {"seeds": list(range(seeds)), "mappers": ["incremental", "global"]},
    }))
    return config


def dag_at_scale(workdir: Path, images: int, seeds: int) -> tuple[float, dict[str, int]]:
    """Time `snakemake -n` on an image folder of ``images`` files with 2 mappers x ``seeds`` seeds."""
    config = write_scale_config(workdir, images, seeds)
    started = time.perf_counter()
    out = subprocess.run([*SNAKEMAKE, "--directory", str(workdir), "--configfile", str(config),
                          "-n", "--quiet", "rules"], capture_output=True, text=True, check=True)
    seconds = time.perf_counter() - started
    counts = {}
    for line in out.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            counts[parts[0]] = int(parts[1])
    return seconds, counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--results", type=Path, help="read timings of an existing results folder")
    parser.add_argument("--skip-demo", action="store_true")
    parser.add_argument("--cores", type=int, default=2)
    args = parser.parse_args()
    report = {}
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_demo:
            results = args.results
            if results is None:
                total = run_demo(Path(tmp) / "demo", args.cores)
                results = Path(tmp) / "demo" / "results"
                print(f"demo workflow: {total:.1f} s wall on {args.cores} cores")
                report["demo_total_s"] = total
            times = stage_times(results)
            print(times.to_string(index=False, float_format=lambda v: f"{v:.1f}"))
            report["stages"] = times.to_dict("records")
        seconds, counts = dag_at_scale(Path(tmp) / "scale", images=1000, seeds=4)
        jobs = sum(v for k, v in counts.items() if k != "total")
        print(f"\nsnakemake -n, 1,000 images x 8 runs: {seconds:.2f} s (target <= 15 s, "
              f"ratio {seconds / 15:.2f} of budget), {jobs} jobs: {counts}")
        report.update(dag_seconds=seconds, dag_jobs=counts)
    out = ROOT / "bench" / "out" / "bench_workflow.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, default=float))


if __name__ == "__main__":
    main()
