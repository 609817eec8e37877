"""Feature extraction in parallel chunk jobs: wall time at 1, 2 and N jobs, identical databases.

A fixed image set (the Strecha fountain and Herz-Jesu photos and the Sceaux castle photos
from ../shared/data, 30 images, each scaled to 1,200 px wide and centre-cropped to 1200x800)
is extracted as the workflow does it: the images split into k chunks, one
`semval extract-features` process per chunk, all k started at once (Snakemake's jobs under
`--cores k`, or k SLURM jobs), then `semval features --chunks ...` merges and matches
(sequential, overlap 10, `--match-threads` threads). For each k it prints the extraction's
wall time, the jobs' CPU time and largest RSS, the merge and matching time, the speed-up
over one job, and checks that every table of the database is identical to the one-job
database's. The load average before each measurement is printed too: the machine may be
shared; each k is measured --repeats times (interleaved) and the fastest kept.

    .venv/bin/python bench/bench_features.py [--jobs 1 2 4] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SETS = ("strecha-fountain-p11", "strecha-herzjesu-p8", "sceaux-castle")
SEMVAL = [sys.executable, "-m", "semval"]
SCENE = {"max_image_size": 1200, "matching": "sequential", "overlap": 10}


def prepare_images(folder: Path, width: int = 1200, height: int = 800) -> list[str]:
    """The bench's images at one size (single_camera), named by set and original name."""
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for source in SETS:
        for path in sorted((DATA / source / "images").iterdir()):
            image = cv2.imread(str(path))
            if image is None:
                continue
            scaled = cv2.resize(image, (width, round(image.shape[0] * width / image.shape[1])),
                                interpolation=cv2.INTER_AREA)
            top = (scaled.shape[0] - height) // 2
            name = f"{source}-{path.stem}.jpg"
            cv2.imwrite(str(folder / name), scaled[top:top + height], [cv2.IMWRITE_JPEG_QUALITY, 95])
            names.append(name)
    return names


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def extract(images: Path, manifest: Path, work: Path, jobs: int) -> tuple[float, list[Path], float, float]:
    """k = ``jobs`` chunk jobs at once: wall seconds, chunk databases, CPU seconds, max RSS (MB)."""
    chunks = [work / f"chunk-{i:04d}.db" for i in range(jobs)]
    started = time.perf_counter()
    procs = [subprocess.Popen([*SEMVAL, "--log", str(work / f"extract-{i}.log"), "extract-features",
                               "--scene-config", json.dumps(SCENE), "--images", str(images),
                               "--manifest", str(manifest), "--chunk", str(i), "--chunks", str(jobs),
                               "--output", str(chunk)]) for i, chunk in enumerate(chunks)]
    cpu, rss = 0.0, 0.0
    for proc in procs:
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode:
            raise RuntimeError(f"extract-features failed; see {work}/extract-*.log")
        cpu += usage.ru_utime + usage.ru_stime
        rss = max(rss, usage.ru_maxrss / 1024)
    return time.perf_counter() - started, chunks, cpu, rss


def merge_and_match(chunks: list[Path], work: Path, threads: int) -> tuple[float, dict, Path]:
    database, summary = work / "database.db", work / "features.json"
    started = time.perf_counter()
    subprocess.run([*SEMVAL, "--log", str(work / "features.log"), "features", "--scene", "bench",
                    "--scene-config", json.dumps(SCENE), "--chunks", *map(str, chunks),
                    "--database", str(database), "--summary", str(summary), "--threads", str(threads)],
                   check=True)
    return time.perf_counter() - started, json.loads(summary.read_text()), database


def tables(database: Path) -> dict[str, list[tuple]]:
    connection = sqlite3.connect(database)
    names = [row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
    rows = {name: connection.execute(f"SELECT * FROM {name} ORDER BY rowid").fetchall() for name in sorted(names)}
    connection.close()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2, 4], help="parallel chunk jobs to time")
    parser.add_argument("--repeats", type=int, default=2, help="measurements per job count (fastest kept)")
    parser.add_argument("--match-threads", type=int, default=2)
    parser.add_argument("--workdir", type=Path, default=None, help="scratch folder (default: a temporary one)")
    args = parser.parse_args()

    root = args.workdir or Path(tempfile.mkdtemp(prefix="bench_features-"))
    images = root / "images"
    names = prepare_images(images)
    manifest = root / "manifest.csv"
    pd.DataFrame({"name": names, "width": 1200, "height": 800, "sha1": ""}).to_csv(manifest, index=False)
    print(f"{len(names)} images at 1200x800 in {images}; {os.cpu_count()} CPUs; load {load()}", flush=True)

    rows, reference = [], None
    for repeat in range(args.repeats):  # job counts interleaved, so a change of load hits all of them
        for jobs in args.jobs:
            work = root / f"jobs{jobs}-{repeat}"
            work.mkdir()
            before = load()
            wall, chunks, cpu, rss = extract(images, manifest, work, jobs)
            match_wall, summary, database = merge_and_match(chunks, work, args.match_threads)
            identical = reference is None or tables(database) == reference
            reference = reference or tables(database)
            rows.append({"jobs": jobs, "repeat": repeat, "load_before": before, "extraction_s": round(wall, 1),
                         "jobs_cpu_s": round(cpu, 1), "max_rss_mb": round(rss), "merge_s": summary["merge_seconds"],
                         "matching_s": summary["matching_seconds"], "features_s": round(match_wall, 1),
                         "total_s": round(wall + match_wall, 1), "identical": identical})
            print(rows[-1], flush=True)
    table = pd.DataFrame(rows).sort_values("extraction_s").groupby("jobs", as_index=False).first()
    one = table.set_index("jobs").loc[min(args.jobs)]
    table["extraction_speedup"] = (one.extraction_s / table.extraction_s).round(2)
    table["total_speedup"] = (one.total_s / table.total_s).round(2)
    print(f"\nfastest of {args.repeats} per job count ({len(names)} images, {summary['keypoints']} keypoints, "
          f"{summary['verified_pairs']} verified pairs; load now {load()}):")
    print(table.drop(columns="repeat").to_string(index=False))
    print(f"\nall databases identical to the first ({args.jobs[0]}-job) one: {bool(pd.DataFrame(rows).identical.all())}")


if __name__ == "__main__":
    main()
