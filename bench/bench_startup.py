"""Job start-up: what each ``semval STAGE`` pays in imports before it works (issue 27).

Every Snakemake job is a fresh interpreter. For each subcommand this times, in fresh
processes, the import of the command line plus the modules that subcommand loads to run
(its stage function's and its options' modules, from semval.cli.STAGES), i.e. the
start-up of its job; ``--results`` adds each
rule's job wall times from a finished run's benchmark files (``results/**/benchmarks``), so
the share of start-up in a light job is visible. Each figure is the fastest and the median
of ``--repeats`` runs (the machine may be shared).

    .venv/bin/python bench/bench_startup.py
    .venv/bin/python bench/bench_startup.py --results results --repeats 7
"""

from __future__ import annotations

import argparse
import csv
import re
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import semval.cli


def command_imports() -> dict[str, list[str]]:
    """Subcommand -> the semval modules its job imports: its stage function's module and its
    config blocks' options classes' (semval.cli.STAGES, imported only when the command runs)."""
    return {stage.name: sorted({target.split(":")[0] for target in
                                (stage.function, *(b.options for b in stage.blocks if b.options))})
            for stage in semval.cli.STAGES}


def timed(code: str, repeats: int) -> tuple[float, float]:
    """Fastest and median wall seconds of ``python -c code`` in fresh interpreters."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True)
        times.append(time.perf_counter() - start)
    return min(times), statistics.median(times)


def job_times(results: Path) -> dict[str, list[float]]:
    """Rule -> wall seconds of its jobs, from the benchmark files Snakemake wrote."""
    out = defaultdict(list)
    for tsv in sorted(results.glob("**/benchmarks/*.tsv")):
        rule = re.split(r"-(?=[a-z]+-seed|\d{4})", tsv.stem)[0]
        with tsv.open() as handle:
            rows = list(csv.DictReader(handle, delimiter="\t"))
        out[rule] += [float(r["s"]) for r in rows]
    return dict(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--results", type=Path, help="a finished run's results folder")
    args = parser.parse_args()

    base, _ = timed("pass", args.repeats)
    cli, cli_median = timed("import semval.cli", args.repeats)
    print(f"python itself: {base:.2f} s; semval's command line: {cli:.2f} s (median {cli_median:.2f})")
    print(f"{'subcommand':16s} {'start-up s':>10s} {'median':>7s}  modules")
    for command, modules in command_imports().items():
        fastest, median = timed("; ".join(["import semval.cli", *(f"import {m}" for m in modules)]), args.repeats)
        print(f"{command:16s} {fastest:10.2f} {median:7.2f}  {', '.join(m.removeprefix('semval.') for m in modules)}")
    if args.results:
        print(f"\njobs of {args.results} (benchmark files): rule, jobs, fastest, slowest wall s")
        for rule, times in sorted(job_times(args.results).items(), key=lambda item: max(item[1])):
            flag = "" if max(times) <= 1.0 else "  over 1 s"
            print(f"{rule:16s} {len(times):4d} {min(times):8.2f} {max(times):8.2f}{flag}")


if __name__ == "__main__":
    main()
