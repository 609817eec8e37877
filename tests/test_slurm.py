"""The workflow on a real (one-node) SLURM through snakemake-executor-plugin-slurm.

Starts munged, slurmctld and slurmd (tests/slurm/local_slurm.py; apt-get installs them if
missing), runs the tiny synthetic scene through `--profile profiles/slurm` and the same config
locally, and requires identical statistics tables. Needs root on Debian, skipped elsewhere.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest
import yaml
from conftest import ROOT, TINY_SYNTHETIC

sys.path.insert(0, str(Path(__file__).resolve().parent / "slurm"))
from local_slurm import LocalSlurm, daemon_pids, pids_mentioning, unavailable_reason  # noqa: E402

pytestmark = pytest.mark.slow

SNAKEMAKE = [sys.executable, "-m", "snakemake", "-s", str(ROOT / "Snakefile")]
# Only what the statistics tables need (not the reports): each SLURM job costs ~14 s of
# submission and status-check latency here.
TARGETS = ["results/statistics.parquet"]
JOB_LINE = re.compile(r"^(local)?(?:rule|checkpoint) (\w+):$", re.MULTILINE)
CONFIG = {
    "scenes": {"tiny": {"synthetic": TINY_SYNTHETIC, "max_image_size": 320}},
    "runs": {"seeds": [0], "mappers": ["incremental"]},
    # Single-threaded features and mapping: COLMAP's multi-threaded matching (and mapping) give
    # slightly different models from one execution to the next. Segmentation asks for 2 CPUs,
    # all the one-node cluster has (a job asking for more would never start).
    "threads": {"features": 1, "segmentation": 2, "mapping": 1, "validation": 1},
}


@pytest.fixture(scope="module")
def slurm_cluster():
    reason = unavailable_reason()
    if reason:
        print(f"test_slurm skipped: {reason}", file=sys.stderr)
        pytest.skip(f"real-SLURM test: {reason}")
    cluster = LocalSlurm.start(timeout=60)
    yield cluster
    logs = cluster.logs()
    leftovers = cluster.stop()
    assert not leftovers, f"slurm/munge processes left behind: {leftovers}\n{logs}"
    assert all(proc.poll() is not None for proc in cluster.procs.values()), cluster.procs
    assert not set(daemon_pids()) - set(cluster.before), daemon_pids()


def _start(cmd, log: Path, env=None) -> subprocess.Popen:
    """Snakemake in its own process group, output to ``log``."""
    with open(log, "wb") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)


def _finish(proc: subprocess.Popen, log: Path, timeout: float) -> str:
    """Wait for ``proc``; on timeout kill its whole process group (Snakemake may ignore SIGTERM)."""
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        pytest.fail(f"{proc.args[:8]}... timed out after {timeout:.0f} s:\n"
                    f"{log.read_text(errors='replace')[-5000:]}")
    text = log.read_text(errors="replace")
    assert proc.returncode == 0, f"snakemake exited with {proc.returncode}:\n{text[-5000:]}"
    return text


def _jobs(log: str, local: bool) -> Counter:
    """Jobs per rule that a Snakemake log announces, local ones (``localrule x:``) or not."""
    return Counter(rule for prefix, rule in JOB_LINE.findall(log) if bool(prefix) == local)


def _statistics(workdir: Path) -> dict[str, pd.DataFrame]:
    """Every statistics table of a results folder, without timing-only columns."""
    tables = {}
    paths = [workdir / "results" / "statistics.parquet",
             *sorted((workdir / "results").glob("*/runs/*/statistics.parquet"))]
    for path in paths:
        table = pd.read_parquet(path)
        tables[str(path.relative_to(workdir))] = table.drop(
            columns=[c for c in table.columns if c.endswith("_seconds")])
    return tables


def test_tiny_workflow_on_slurm_matches_a_local_run(slurm_cluster, tmp_path):
    started = time.monotonic()
    local, cluster = tmp_path / "local", tmp_path / "cluster"
    for workdir in (local, cluster):
        workdir.mkdir()
        (workdir / "config.yaml").write_text(yaml.safe_dump(CONFIG))

    local_run = _start([*SNAKEMAKE, "--directory", str(local), "--configfile",
                        str(local / "config.yaml"), "--cores", "2", *TARGETS], tmp_path / "local.log")
    slurm_run = _start([
        *SNAKEMAKE, "--directory", str(cluster), "--configfile", str(cluster / "config.yaml"),
        "--profile", str(ROOT / "profiles" / "slurm"),
        # This cluster has no accounting (sacct fails) and should answer quickly.
        "--slurm-status-command", "squeue", "--slurm-init-seconds-before-status-checks", "2",
        "--max-status-checks-per-second", "10", "--slurm-keep-successful-logs",
        "--default-resources", "mem_mb=2000", "runtime=30", f"slurm_partition={slurm_cluster.partition}",
        "--jobs", "4", "--retries", "0", "--latency-wait", "10", *TARGETS,
    ], tmp_path / "slurm.log", env=slurm_cluster.env)
    try:
        slurm_log = _finish(slurm_run, tmp_path / "slurm.log", timeout=480)  # a hang guard, not a timing
        local_log = _finish(local_run, tmp_path / "local.log",
                            timeout=max(10, 510 - (time.monotonic() - started)))
    finally:
        for proc in (slurm_run, local_run):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)

    # The jobs really ran on SLURM: every job the local run ran was a remote job there, and is
    # one completed SLURM job run in the cluster workdir, with the plugin's SLURM log file.
    expected = _jobs(local_log, local=True)
    assert expected["reconstruct"] == 1 and expected["features"] == 1, local_log[-3000:]
    assert _jobs(slurm_log, local=False) == expected, slurm_log[-3000:]
    assert not _jobs(slurm_log, local=True), slurm_log[-3000:]
    jobs = [j for j in slurm_cluster.completed_jobs() if j.get("WorkDir") == str(cluster)]
    assert len(jobs) == sum(expected.values()), (jobs, slurm_log[-3000:])
    assert {j["JobState"] for j in jobs} == {"COMPLETED"}, jobs
    assert all(j["Partition"] == slurm_cluster.partition for j in jobs)
    slurm_logs = cluster / ".snakemake" / "slurm_logs"
    for rule, count in expected.items():
        ids = {p.stem for p in (slurm_logs / f"rule_{rule}").rglob("*.log")}
        assert len(ids) == count and ids <= {j["JobId"] for j in jobs}, (rule, ids)
    # squeue must not see anything left of this run.
    queue = subprocess.run(["squeue", "-h", "-o", "%i %T"], env=slurm_cluster.env,
                           capture_output=True, text=True, timeout=10)
    assert queue.returncode == 0 and queue.stdout.strip() == "", queue

    # Identical statistics, table by table.
    local_tables, cluster_tables = _statistics(local), _statistics(cluster)
    assert sorted(local_tables) == sorted(cluster_tables)
    # the aggregate, the run's and its repaired run's
    assert "results/statistics.parquet" in local_tables and len(local_tables) == 3
    for name, table in local_tables.items():
        assert len(table) > 1 and "raw" in set(table.stage), name
        pd.testing.assert_frame_equal(cluster_tables[name], table, check_exact=True, obj=name)
    raw = local_tables["results/statistics.parquet"].query("stage == 'raw'").iloc[0]
    assert raw.status == "ok" and raw.registered_images > 0

    # Nothing of Snakemake or of the jobs is left running.
    assert not pids_mentioning(str(cluster)) and not pids_mentioning(str(local))
