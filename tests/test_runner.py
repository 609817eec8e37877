"""A stage's own lines in its log, COLMAP's (glog, abort traces) in the .colmap.log beside it."""

from __future__ import annotations

import subprocess
import sys

STAGE = """
import os, sys
from pathlib import Path
from semval import logger
from semval.io import InputError
from semval.runner import run_stage

def stage():
    logger.info("the stage's own line")
    print("a print of the stage")
    os.write(2, b"F1221 database.cc:42] Check failed: SQLITE_FULL\\n*** Check failure stack trace: ***\\n")
    if os.fork() == 0:  # a forked child, as feature extraction runs COLMAP
        os.write(2, b"terminate called after throwing an instance of 'std::runtime_error'\\n")
        os._exit(0)
    os.wait()
    if sys.argv[2] == "fail":
        raise InputError("results/s/database.db: No space left on device; free space there")

sys.exit(run_stage(Path(sys.argv[1]), stage))
"""


def _run(tmp_path, outcome):
    log = tmp_path / "logs" / "features.log"
    done = subprocess.run([sys.executable, "-c", STAGE, str(log), outcome], capture_output=True, text=True,
                          timeout=120)
    return done, log, tmp_path / "logs" / "features.colmap.log"


def test_colmap_output_goes_beside_the_log_and_the_error_line_names_it(tmp_path):
    done, log, native = _run(tmp_path, "fail")
    assert done.returncode == 2
    line = (f"error: results/s/database.db: No space left on device; free space there "
            f"(COLMAP's output: {native})")
    assert done.stderr.strip().splitlines() == [line]
    own = log.read_text()
    assert "the stage's own line" in own and "a print of the stage" in own and own.rstrip().endswith(line)
    assert "Check failed" not in own and "stack trace" not in own and "terminate called" not in own
    colmap = native.read_text()
    assert "Check failure stack trace" in colmap and "terminate called" in colmap


def test_a_stage_that_succeeds_leaves_both_logs_and_says_nothing(tmp_path):
    done, log, native = _run(tmp_path, "ok")
    assert done.returncode == 0 and done.stderr == "" and done.stdout == ""
    assert "the stage's own line" in log.read_text() and "Check failed" in native.read_text()
