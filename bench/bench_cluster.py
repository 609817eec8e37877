"""Cluster cost of a 1,000-image x 8-run scene with the SLURM profile (a dry run; no SLURM needed).

Generates an image folder of 1,000 (empty) files and a config of 2 mappers x 4 seeds, runs
`snakemake -n --profile profiles/slurm` on it, and prints

* the `snakemake -n` wall time and the number of jobs per rule (there must be no per-image jobs:
  segmentation is chunked, features/matching is one job per scene, mapping and validation
  one job per run);
* per rule the resources each job would ask SLURM for (threads -> --cpus-per-task, mem_mb ->
  --mem, runtime -> --time), read from the dry run's job listing, i.e. the rules' own formulas
  evaluated at 1,000 images, first attempt;
* the reserved cost per stage: jobs x threads x runtime (core-hours) and jobs x mem_mb x runtime
  (GB-hours). These are what the scheduler reserves (requests are upper bounds), not measured.

Usage: .venv/bin/python bench/bench_cluster.py [--images 1000] [--seeds 4]
Writes bench/out/bench_cluster.json.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

from bench_workflow import write_scale_config  # (one generator for both benchmarks)

ROOT = Path(__file__).resolve().parents[1]
SNAKEMAKE = [sys.executable, "-m", "snakemake", "-s", str(ROOT / "Snakefile")]
JOB_HEADER = re.compile(r"^(?:local)?(?:rule|checkpoint) (\w+):$")
PER_IMAGE_LIMIT = 50  # a rule with more jobs than this at 1,000 images scales per image


def dry_run(workdir: Path, config: Path) -> tuple[float, str]:
    cmd = [*SNAKEMAKE, "--directory", str(workdir), "--configfile", str(config),
           "--profile", str(ROOT / "profiles" / "slurm"), "-n",
           # A dry run caps threads at --cores (1 if unset); a SLURM run does not.
           "--cores", "1024"]
    started = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    seconds = time.perf_counter() - started
    if out.returncode != 0:
        raise SystemExit(f"snakemake -n failed:\n{out.stderr[-4000:]}")
    return seconds, out.stdout + out.stderr


def parse_jobs(listing: str) -> list[dict]:
    """One dict per job of a `snakemake -n` listing: rule, threads, resources."""
    jobs, current = [], None
    for line in listing.splitlines():
        header = JOB_HEADER.match(line)
        if header:
            current = {"rule": header.group(1), "threads": 1, "resources": {}}
            jobs.append(current)
        elif current is not None and line.startswith("    threads:"):
            current["threads"] = int(line.split(":", 1)[1])
        elif current is not None and line.startswith("    resources:"):
            for item in line.split(":", 1)[1].split(","):
                key, _, value = item.strip().partition("=")
                current["resources"][key] = value
        elif not line.strip():
            current = None
    return jobs


def stage_table(jobs: list[dict]) -> dict[str, dict]:
    stages = defaultdict(lambda: {"jobs": 0, "threads": set(), "mem_mb": set(), "runtime_min": set(),
                                  "core_hours": 0.0, "gb_hours": 0.0})
    for job in jobs:
        if job["rule"] == "all":
            continue
        res = job["resources"]
        mem, runtime = int(float(res.get("mem_mb", 0))), int(float(res.get("runtime", 0)))
        stage = stages[job["rule"]]
        stage["jobs"] += 1
        stage["threads"].add(job["threads"])
        stage["mem_mb"].add(mem)
        stage["runtime_min"].add(runtime)
        stage["core_hours"] += job["threads"] * runtime / 60
        stage["gb_hours"] += mem / 1000 * runtime / 60
    return {rule: {**s, **{k: sorted(s[k]) for k in ("threads", "mem_mb", "runtime_min")}}
            for rule, s in stages.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=int, default=1000)
    parser.add_argument("--seeds", type=int, default=4, help="seeds per mapper (2 mappers)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        config = write_scale_config(workdir, args.images, args.seeds)
        seconds, listing = dry_run(workdir, config)
    jobs = parse_jobs(listing)
    counts = Counter(job["rule"] for job in jobs)
    stages = stage_table(jobs)
    runs = 2 * args.seeds
    print(f"snakemake -n --profile profiles/slurm, {args.images:,} images x {runs} runs: "
          f"{seconds:.2f} s, {sum(counts.values())} jobs ({sum(counts.values()) - counts['all']} "
          f"SLURM jobs + the local target rule all)")
    print(f"\n{'rule':<18}{'jobs':>6}{'threads':>9}{'mem_mb':>9}{'runtime':>9}{'core-h':>9}{'GB-h':>9}")
    fmt = lambda values: "/".join(str(v) for v in values)  # noqa: E731
    for rule, s in stages.items():
        print(f"{rule:<18}{s['jobs']:>6}{fmt(s['threads']):>9}{fmt(s['mem_mb']):>9}"
              f"{fmt(s['runtime_min']) + ' m':>9}{s['core_hours']:>9.1f}{s['gb_hours']:>9.1f}")
    total_core_h = sum(s["core_hours"] for s in stages.values())
    total_gb_h = sum(s["gb_hours"] for s in stages.values())
    print(f"{'total':<18}{sum(s['jobs'] for s in stages.values()):>6}{'':>27}"
          f"{total_core_h:>9.1f}{total_gb_h:>9.1f}")
    print("\n(requests of the first attempt; a retry doubles mem_mb and runtime. core-h = jobs x "
          "threads x runtime, GB-h = jobs x mem x runtime: reserved, not measured.)")
    per_image = {rule: n for rule, n in counts.items() if n > PER_IMAGE_LIMIT}
    if per_image:
        print(f"WARNING: per-image jobs: {per_image}")
    out = ROOT / "bench" / "out" / "bench_cluster.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"images": args.images, "runs": runs, "dry_run_seconds": seconds,
                               "jobs": dict(counts), "stages": stages}, indent=2))
    if per_image:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
