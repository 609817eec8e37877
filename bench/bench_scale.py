"""How the whole workflow's cost grows with the number of frames (issue 16, Brighton scale).

Per size N, config/examples/walk.yaml (the synthetic square as a video-like walk, 480x360,
3.6 degrees of the ring per frame: 100 frames a loop) with N frames is run end to end in a
scratch directory with the repo's Snakefile, as a user would run one walk: `matching:
sequential` (overlap 10), one run (incremental mapper, seed 0, one mapping thread) with its
repaired run (`runs.repair`, the default), the scene's GT labels as masks. Printed:

1. per stage (rule; chunked rules summed over their jobs) job wall time, CPU time and peak
   RSS from Snakemake's benchmark files (their CPU time is low for jobs of under a minute:
   the 300-frame mapping job's 15.3 s, against 49.9 s for its command run alone), per size, with the growth exponent between sizes
   (log-log slope) and each stage's share of the run (synthesize, the data generator, is
   shown but left out of the total: a user has frames already);
2. the validation stages' share (validate, and validate + registration; target <= 10%), and
   per repaired run the path its repair took (refined, remapped, none), its time against the
   raw run's mapping and both runs' GT cameras within the threshold;
3. where the largest size did not finish (``--stop-at``), each stage extrapolated to it
   from the exponent between the two largest finished sizes, marked as extrapolated;
4. with ``--mapping-threads-at N``: the finished run's mapping repeated outside Snakemake
   with 1 and 2 threads on the same database, time and how the two models differ
   (registered images, points, camera centres after a similarity alignment, and each
   against the GT cameras);
5. with ``--matching-threads-at N``: the finished run's matching (its sequential pair list,
   verified, seeded) repeated outside Snakemake in 1 and 2 matching processes on a copy of
   its database without matches: wall and CPU time, the cores a process kept busy (CPU /
   wall), and whether the two databases' matches and two-view geometries are identical.

Usage: nice -n 5 .venv/bin/python bench/bench_scale.py [--sizes 100 300 1000]
       [--stop-at 14:25] [--mapping-threads-at 300] [--matching-threads-at 300]
       [--workdir /tmp/semval-scale]
Figures go to bench/out/bench_scale.json.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml
from bench_features import tables  # the table-for-table identity check of the matched databases

ROOT = Path(__file__).resolve().parents[1]
SNAKEMAKE = [sys.executable, "-m", "snakemake", "-s", str(ROOT / "Snakefile")]
WALK_CONFIG = ROOT / "config" / "examples" / "walk.yaml"
SCENE = "walk"
SETUP_STAGES = {"synthesize"}  # generating the data set, not part of a user's run
VALIDATION_STAGES = ("validate", "registration")


def walk_config(frames: int) -> dict:
    """config/examples/walk.yaml with ``frames`` frames at its step of the ring per frame."""
    config = yaml.safe_load(WALK_CONFIG.read_text())
    synthetic = config["scenes"][SCENE]["synthetic"]
    degrees_per_frame = synthetic["path_degrees"] / synthetic["num_images"]
    synthetic.update(num_images=frames, path_degrees=degrees_per_frame * frames)
    return config


def run_workflow(workdir: Path, config: dict, cores: int, deadline: dt.datetime | None) -> dict:
    """Snakemake on ``config`` in ``workdir``; stopped (its process group) at ``deadline``."""
    workdir.mkdir(parents=True, exist_ok=True)
    config_path = workdir / "config.yaml"
    config_path.write_text(yaml.safe_dump(config))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # the jobs import this checkout's package
    started = time.perf_counter()
    with open(workdir / "snakemake.log", "w") as log:
        proc = subprocess.Popen([*SNAKEMAKE, "--directory", str(workdir), "--configfile", str(config_path),
                                 "--cores", str(cores), "--rerun-incomplete"],
                                stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        timeout = None if deadline is None else max((deadline - dt.datetime.now()).total_seconds(), 1)
        try:
            returncode = proc.wait(timeout=timeout)
            stopped = False
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGTERM)
            returncode = proc.wait()
            stopped = True
    return {"elapsed_s": time.perf_counter() - started, "returncode": returncode, "stopped": stopped}


def stage_costs(results: Path) -> pd.DataFrame:
    """One row per stage: job wall seconds, CPU seconds (summed over a rule's jobs), peak RSS."""
    rows = []
    for tsv in sorted(results.rglob("benchmarks/*.tsv")):
        bench = pd.read_csv(tsv, sep="\t")
        stage = tsv.stem.split("-")[0]
        rows.append({"stage": stage, "wall_s": float(bench.s.iloc[0]), "cpu_s": float(bench.cpu_time.iloc[0]),
                     "max_rss_mb": float(bench.max_rss.iloc[0])})
    if not rows:
        return pd.DataFrame(columns=["stage", "jobs", "wall_s", "cpu_s", "max_rss_mb"]).set_index("stage")
    jobs = pd.DataFrame(rows)
    return jobs.groupby("stage").agg(jobs=("wall_s", "size"), wall_s=("wall_s", "sum"),
                                     cpu_s=("cpu_s", "sum"), max_rss_mb=("max_rss_mb", "max"))


def growth_exponents(costs: dict[int, pd.DataFrame], column: str) -> pd.DataFrame:
    """log-log slope of ``column`` between consecutive sizes, per stage."""
    sizes = sorted(costs)
    table = pd.DataFrame({n: costs[n][column] for n in sizes})
    slopes = {f"k {a}->{b}": np.log(table[b] / table[a]) / np.log(b / a) for a, b in zip(sizes, sizes[1:])}
    return pd.DataFrame(slopes)


def extrapolate(costs: dict[int, pd.DataFrame], finished: list[int], target: int) -> pd.DataFrame:
    """Each stage's wall and CPU time at ``target`` from the exponent of the two largest finished sizes."""
    small, large = sorted(finished)[-2:]
    out = {}
    for column in ("wall_s", "cpu_s"):
        exponent = np.log(costs[large][column] / costs[small][column]) / np.log(large / small)
        out[column] = costs[large][column] * (target / large) ** exponent
        out[f"k_{column}"] = exponent
    return pd.DataFrame(out)


def shares(stages: pd.DataFrame) -> dict:
    """The validation stages' share of the run (synthesize left out), in wall and CPU time."""
    run = stages.drop(index=[s for s in SETUP_STAGES if s in stages.index])
    total_wall, total_cpu = run.wall_s.sum(), run.cpu_s.sum()
    validation = run.reindex(list(VALIDATION_STAGES)).fillna(0)
    return {"run_wall_s": total_wall, "run_cpu_s": total_cpu,
            "dominant_stage": str(run.wall_s.idxmax()), "dominant_share": run.wall_s.max() / total_wall,
            "validate_share": validation.wall_s["validate"] / total_wall,
            "validation_share": validation.wall_s.sum() / total_wall,
            "validation_cpu_share": validation.cpu_s.sum() / total_cpu}


def timed_process(command: list[str], failure: str, **popen) -> dict:
    """Run ``command`` (this repo's semval on its path); wall, CPU (its children's included)
    and peak RSS. A non-zero exit raises ``failure``."""
    started = time.perf_counter()
    proc = subprocess.Popen(command, env={**os.environ, "PYTHONPATH": str(ROOT)}, **popen)
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(failure)
    return {"wall_s": time.perf_counter() - started, "cpu_s": usage.ru_utime + usage.ru_stime,
            "max_rss_mb": usage.ru_maxrss / 1024}


def timed_mapping(workdir: Path, threads: int, output: Path) -> dict:
    """The run's mapping repeated with ``threads`` threads; wall, CPU and peak RSS of the process."""
    scene_dir = workdir / "results" / SCENE
    output.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "semval", "--log", str(output / "reconstruct.log"), "reconstruct",
               "--database", str(scene_dir / "database.db"), "--images", str(scene_dir / "images"),
               "--output", str(output / "sparse"), "--result", str(output / "reconstruction.json"),
               "--mapper", "incremental", "--seed", "0", "--threads", str(threads)]
    return {"threads": threads, **timed_process(
        command, f"mapping with {threads} threads failed: see {output / 'reconstruct.log'}")}


def compare_mapping_threads(workdir: Path) -> pd.DataFrame:
    """Mapping with 1 and 2 threads on the finished run's database, the models compared."""
    import pycolmap

    from semval.evaluation.compare import compare_pair

    out = workdir / "mapping-threads"
    timings = [timed_mapping(workdir, threads, out / f"threads-{threads}") for threads in (1, 2)]
    models = [pycolmap.Reconstruction(str(out / f"threads-{t['threads']}" / "sparse")) for t in timings]
    gt = pycolmap.Reconstruction(str(workdir / "results" / SCENE / "synthetic" / "gt_sparse"))
    rows = []
    for timing, model, other in zip(timings, models, models[::-1]):
        to_other = compare_pair(model, other, 0.05)
        to_gt = compare_pair(model, gt, 0.05)
        rows.append({**timing, "registered": model.num_reg_images(), "points": model.num_points3D(),
                     "observations": sum(p.track.length() for p in model.points3D.values()),
                     "median_diff_to_other": to_other["median_relative_error"],
                     "max_diff_to_other": to_other["max_relative_error"],
                     "gt_median_error": to_gt["median_relative_error"],
                     "gt_max_error": to_gt["max_relative_error"], "gt_within_5pct": to_gt["fraction_within"]})
    return pd.DataFrame(rows).set_index("threads")


MATCH_SNIPPET = """
import sys, shutil
from pathlib import Path
import cv2  # noqa: F401  (before pycolmap: docs/guide.md)
import pycolmap
from semval.sfm.features import FeatureOptions, pair_list, match_listed_pairs
source, copy, threads, overlap = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
shutil.copyfile(source, copy)
with pycolmap.Database.open(str(copy)) as db:
    db.clear_matches()
    db.clear_two_view_geometries()
pairs = pair_list(copy, FeatureOptions.from_scene({"matching": "sequential", "overlap": overlap}))
match_listed_pairs(copy, pairs, threads, copy)
"""


def timed_matching(workdir: Path, threads: int, output: Path) -> dict:
    """The run's sequential matching repeated in ``threads`` processes on a copy of its
    database without matches; wall and CPU (the matching processes included)."""
    config = yaml.safe_load((workdir / "config.yaml").read_text())
    overlap = int(config["scenes"][SCENE].get("overlap", 10))
    output.mkdir(parents=True, exist_ok=True)
    copy = output / f"database-{threads}.db"
    timing = timed_process([sys.executable, "-c", MATCH_SNIPPET, str(workdir / "results" / SCENE / "database.db"),
                            str(copy), str(threads), str(overlap)], f"matching in {threads} processes failed",
                           stderr=subprocess.DEVNULL)
    return {"processes": threads, "wall_s": timing["wall_s"], "cpu_s": timing["cpu_s"],
            "cores_busy": timing["cpu_s"] / timing["wall_s"], "database": copy}


def compare_matching_threads(workdir: Path) -> pd.DataFrame:
    """Matching in 1 and 2 processes on the finished run's database, the databases compared."""
    out = workdir / "matching-threads"
    timings = [timed_matching(workdir, threads, out) for threads in (1, 2)]
    identical = tables(timings[0]["database"]) == tables(timings[1]["database"])  # every table, row for row
    for timing in timings:
        timing["identical_to_1"] = identical
        timing["database"].unlink()
    return pd.DataFrame([{k: v for k, v in t.items() if k != "database"} for t in timings]).set_index("processes")


def repair_outcomes(results: Path) -> pd.DataFrame:
    """Per repaired run: the path its repair took (refined, remapped, none), whether it was
    kept, the repair's time against its raw run's mapping, and both runs' GT cameras within
    the threshold."""
    rows = []
    for repaired in sorted((results / SCENE / "runs").glob("*-repaired")):
        base = repaired.with_name(repaired.name.removesuffix("-repaired"))
        result = json.loads((repaired / "reconstruction.json").read_text())
        mapping_s = json.loads((base / "reconstruction.json").read_text())["seconds"]
        within = {}
        for name, run in (("raw", base), ("repaired", repaired)):
            table = run / "statistics.parquet"
            within[name] = float(pd.read_parquet(table)["gt_fraction_within"].iloc[0]) if table.exists() else None
        rows.append({"run": base.name, "repair_path": result.get("repair_path", ""),
                     "repair_decision": result.get("repair_decision", ""), "repair_s": result["seconds"],
                     "mapping_s": mapping_s, "repair/mapping": result["seconds"] / max(mapping_s, 1e-9),
                     "gt_within_raw": within["raw"], "gt_within_repaired": within["repaired"]})
    return pd.DataFrame(rows).set_index("run") if rows else pd.DataFrame()


def print_table(title: str, table: pd.DataFrame, digits: int = 2) -> None:
    print(f"\n{title}\n{table.to_string(float_format=lambda v: f'{v:.{digits}f}')}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--cores", type=int, default=2)
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/semval-scale"))
    parser.add_argument("--stop-at", help="HH:MM (machine clock): stop the run still going then")
    parser.add_argument("--mapping-threads-at", type=int, help="compare 1 and 2 mapping threads at this size")
    parser.add_argument("--matching-threads-at", type=int, help="compare 1 and 2 matching processes at this size")
    parser.add_argument("--reuse", action="store_true", help="read finished sizes' results, run the rest")
    args = parser.parse_args()
    deadline = None
    if args.stop_at:
        hour, minute = (int(v) for v in args.stop_at.split(":"))
        deadline = dt.datetime.now().replace(hour=hour, minute=minute, second=0, microsecond=0)

    costs, runs, finished = {}, {}, []
    for frames in sorted(args.sizes):
        workdir = args.workdir / f"n{frames}"
        done = (workdir / "results" / "report" / "index.html").exists()
        if not (args.reuse and done):
            if deadline is not None and dt.datetime.now() >= deadline:
                print(f"N = {frames}: not started, past --stop-at")
                continue
            runs[frames] = run_workflow(workdir, walk_config(frames), args.cores, deadline)
            done = runs[frames]["returncode"] == 0
            print(f"N = {frames}: {runs[frames]['elapsed_s']:.0f} s elapsed, "
                  f"{'finished' if done else 'STOPPED at --stop-at' if runs[frames]['stopped'] else 'FAILED'}",
                  flush=True)
        costs[frames] = stage_costs(workdir / "results")
        if done:
            finished.append(frames)

    report = {"sizes": sorted(costs), "finished": finished, "runs": runs, "config": walk_config(max(args.sizes))}
    for column, unit in (("wall_s", "job wall time, s"), ("cpu_s", "CPU time, s"), ("max_rss_mb", "peak RSS, MB")):
        table = pd.DataFrame({f"N={n}": costs[n][column] for n in sorted(costs)})
        print_table(f"{unit} per stage", table, 1)
        report[column] = table.to_dict()
    for n in finished:
        print(f"\nN = {n}: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                                         for k, v in shares(costs[n]).items()))
        report.setdefault("shares", {})[n] = shares(costs[n])
    if len(finished) >= 2:
        exponents = growth_exponents({n: costs[n] for n in finished}, "wall_s")
        print_table("growth exponent of job wall time (log-log slope between sizes)", exponents)
        report["exponents_wall"] = exponents.to_dict()
        print_table("growth exponent of CPU time",
                    growth_exponents({n: costs[n] for n in finished}, "cpu_s"))
        largest = max(args.sizes)
        if largest not in finished:
            estimate = extrapolate(costs, finished, largest)
            print_table(f"EXTRAPOLATED to N = {largest} (not measured) from the exponents "
                        f"{sorted(finished)[-2]}->{sorted(finished)[-1]}", estimate)
            print(f"EXTRAPOLATED N = {largest}: " + ", ".join(
                f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in shares(estimate).items()))
            report["extrapolated"] = {"size": largest, "stages": estimate.to_dict(), "shares": shares(estimate)}
    for n in finished:
        outcomes = repair_outcomes(args.workdir / f"n{n}" / "results")
        if len(outcomes):
            print_table(f"N = {n}: the repair (path, time against the raw run's mapping, GT within)", outcomes, 3)
            report.setdefault("repair", {})[n] = outcomes.reset_index().to_dict("records")
    if args.mapping_threads_at in finished:
        threads = compare_mapping_threads(args.workdir / f"n{args.mapping_threads_at}")
        print_table(f"mapping at N = {args.mapping_threads_at}, 1 vs 2 threads (centre differences in "
                    "fractions of the camera extent)", threads, 4)
        print(f"speed-up 2 threads: {threads.wall_s[1] / threads.wall_s[2]:.2f}x wall, "
              f"CPU {threads.cpu_s[2] / threads.cpu_s[1]:.2f}x")
        report["mapping_threads"] = threads.reset_index().to_dict("records")
    if args.matching_threads_at in finished:
        matching = compare_matching_threads(args.workdir / f"n{args.matching_threads_at}")
        print_table(f"matching at N = {args.matching_threads_at}, 1 vs 2 processes (cores_busy: CPU / wall)",
                    matching)
        print(f"speed-up 2 processes: {matching.wall_s[1] / matching.wall_s[2]:.2f}x wall, "
              f"databases identical: {bool(matching.identical_to_1.all())}")
        report["matching_threads"] = matching.reset_index().to_dict("records")
    out = ROOT / "bench" / "out" / "bench_scale.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, default=float))


if __name__ == "__main__":
    main()
