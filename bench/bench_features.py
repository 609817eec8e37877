"""Feature extraction in parallel chunk jobs: wall time at 1, 2 and N jobs, identical databases.

The images: the Strecha fountain and Herz-Jesu photos and the Sceaux castle photos from
../shared/data (30 photos), each at every ``--scales`` s: scaled to 1,200 x s px wide and
cut into s x s tiles of 1200x800 (s = 1 is the photo's centre; s = 2 gives 4 tiles of it,
each a downscale, nothing enlarged), so the default 1 2 gives 150 distinct images.

Extraction is run as the workflow runs it: the images dealt into k chunks
(``features.chunk_names``), one `semval extract-features` process per chunk, all k started
at once (Snakemake's jobs under `--cores k`, or k SLURM jobs). Per k: the wall time, the
jobs' CPU time, the largest RSS, the slowest and fastest chunk's own extraction seconds,
the speed-up over one job, and whether the merged database (``merge_chunks``) is identical
table for table to the one-job database. Each k is measured ``--repeats`` times,
interleaved, and the fastest kept; the load average before each measurement is printed (the
machine may be shared).

Then the whole stage on one core and on two: one job's chunk merged and matched
(`semval features`, sequential, overlap 10) on 1 thread, against two jobs' chunks on
2 threads, and whether the two matched databases are identical.

    .venv/bin/python bench/bench_features.py [--jobs 1 2 4] [--repeats 2] [--scales 1 2]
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

from semval.sfm.features import CHUNK_TABLE, merge_chunks

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SETS = ("strecha-fountain-p11", "strecha-herzjesu-p8", "sceaux-castle")
SEMVAL = [sys.executable, "-m", "semval"]
SCENE = {"max_image_size": 1200, "matching": "sequential", "overlap": 10}
WIDTH, HEIGHT = 1200, 800


def prepare_images(folder: Path, scales: list[int]) -> list[str]:
    """The bench's 1200x800 images (one size: single_camera), named by set, photo, scale and tile."""
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for source in SETS:
        for path in sorted((DATA / source / "images").iterdir()):
            photo = cv2.imread(str(path))
            if photo is None:
                continue
            for scale in scales:
                width = WIDTH * scale
                scaled = cv2.resize(photo, (width, round(photo.shape[0] * width / photo.shape[1])),
                                    interpolation=cv2.INTER_AREA)
                top = (scaled.shape[0] - HEIGHT * scale) // 2
                for row in range(scale):
                    for column in range(scale):
                        y, x = top + row * HEIGHT, column * WIDTH
                        name = f"{source}-{path.stem}-s{scale}-{row}{column}.jpg"
                        cv2.imwrite(str(folder / name), scaled[y:y + HEIGHT, x:x + WIDTH],
                                    [cv2.IMWRITE_JPEG_QUALITY, 95])
                        names.append(name)
    return sorted(names)


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def extract(images: Path, manifest: Path, work: Path, jobs: int) -> dict:
    """k = ``jobs`` chunk jobs at once: their chunk databases, wall and CPU seconds, max RSS
    (MB), and the slowest and fastest chunk's extraction seconds (as each job timed it)."""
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
    wall = time.perf_counter() - started
    seconds = [chunk_seconds(chunk) for chunk in chunks]
    return {"chunks": chunks, "wall": wall, "cpu": cpu, "rss": rss, "slowest": max(seconds), "fastest": min(seconds)}


def chunk_seconds(chunk: Path) -> float:
    connection = sqlite3.connect(chunk)
    (seconds,) = connection.execute(f"SELECT seconds FROM {CHUNK_TABLE}").fetchone()
    connection.close()
    return seconds


def merge_and_match(chunks: list[Path], work: Path, threads: int) -> tuple[float, dict, Path]:
    database, summary = work / f"database-{threads}.db", work / f"features-{threads}.json"
    started = time.perf_counter()
    subprocess.run([*SEMVAL, "--log", str(work / f"features-{threads}.log"), "features", "--scene", "bench",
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
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 2], help="tilings of each photo (see above)")
    parser.add_argument("--workdir", type=Path, default=None, help="scratch folder (default: a temporary one)")
    args = parser.parse_args()

    root = args.workdir or Path(tempfile.mkdtemp(prefix="bench_features-"))
    images = root / "images"
    names = prepare_images(images, args.scales)
    manifest = root / "manifest.csv"
    pd.DataFrame({"name": names, "width": WIDTH, "height": HEIGHT, "sha1": ""}).to_csv(manifest, index=False)
    print(f"{len(names)} images at {WIDTH}x{HEIGHT} in {images}; {os.cpu_count()} CPUs; load {load()}", flush=True)

    rows, reference, kept = [], None, {}
    for repeat in range(args.repeats):  # job counts interleaved, so a change of load hits all of them
        for jobs in args.jobs:
            work = root / f"jobs{jobs}-{repeat}"
            work.mkdir()
            before = load()
            run = extract(images, manifest, work, jobs)
            merged = work / "merged.db"
            merge_chunks(run["chunks"], merged, single_camera=True)
            identical = reference is None or tables(merged) == reference
            reference = reference or tables(merged)
            rows.append({"jobs": jobs, "repeat": repeat, "load_before": before, "extraction_s": round(run["wall"], 1),
                         "jobs_cpu_s": round(run["cpu"], 1), "max_rss_mb": round(run["rss"]),
                         "slowest_chunk_s": round(run["slowest"], 1), "fastest_chunk_s": round(run["fastest"], 1),
                         "identical": identical})
            print(rows[-1], flush=True)
            if jobs not in kept or run["wall"] < kept[jobs]["wall"]:
                kept[jobs] = run
    table = pd.DataFrame(rows).sort_values("extraction_s").groupby("jobs", as_index=False).first()
    one = table.set_index("jobs").loc[min(args.jobs)]
    table["speedup"] = (one.extraction_s / table.extraction_s).round(2)
    print(f"\nextraction, fastest of {args.repeats} per job count ({len(names)} images; load now {load()}):")
    print(table.drop(columns="repeat").to_string(index=False))
    print(f"all merged databases identical to the first ({args.jobs[0]}-job) one: {bool(pd.DataFrame(rows).identical.all())}")

    if {1, 2} <= set(kept):
        stage = {}
        for jobs in (1, 2):
            before = load()
            seconds, summary, database = merge_and_match(kept[jobs]["chunks"], root, threads=jobs)
            stage[jobs] = {"load_before": before, "extraction_s": round(kept[jobs]["wall"], 1),
                           "merge_s": summary["merge_seconds"], "matching_s": summary["matching_seconds"],
                           "stage_s": round(kept[jobs]["wall"] + seconds, 1), "database": database,
                           "pairs": summary["verified_pairs"], "inlier_matches": summary["inlier_matches"]}
        frame = pd.DataFrame(stage).T.drop(columns="database")
        frame.index.name = "cores (jobs, matching threads)"
        print("\nthe whole stage, extraction + `semval features` (merge, sequential matching):")
        print(frame.to_string())
        print(f"whole stage speed-up on 2 cores: {stage[1]['stage_s'] / stage[2]['stage_s']:.2f}x; matched databases "
              f"identical: {tables(stage[1]['database']) == tables(stage[2]['database'])}")


if __name__ == "__main__":
    main()
