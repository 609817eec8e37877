"""Running one stage: its output in a log file, bad input and full disks as one line, exit 2.

Every entry point (``semval STAGE``) goes through :func:`run_stage`, so exit codes and
error lines are the same for every rule. It lives below every stage module, so no stage
imports the command line.
"""

from __future__ import annotations

import errno
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path

from semval import logger
from semval.io import InputError


def native_log(log: Path) -> Path:
    """Where a stage's native output goes: ``{job}.colmap.log`` beside its log ``{job}.log``."""
    return log.with_name(f"{log.stem}.colmap.log")


def _redirect_output(log: Path | None) -> int:
    """Send the stage's own lines (Python's stdout and stderr: the package logger, progress
    bars, tracebacks) to ``log``, and what C++ writes to fds 1 and 2 (COLMAP's glog lines and
    abort traces, also from forked children) to :func:`native_log`, so that the log Snakemake
    shows for a failed job holds the project's lines only; return the old stderr."""
    saved = os.dup(2)
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        sys.stdout.flush()
        sys.stderr.flush()
        fd = os.open(native_log(log), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        # open for the rest of the process: every later line of the stage goes there
        sys.stdout = sys.stderr = open(log, "w", buffering=1, encoding="utf-8", errors="replace")  # noqa: SIM115
    return saved


def _log_to_stderr() -> None:
    """The package logger's one handler: the (redirected) stderr, so lines land in the log."""
    for handler in list(logger.handlers):
        logger.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s [%(module)s] %(message)s", "%H:%M:%S"))
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)


class _TerminalWarnings(logging.Handler):
    """Warnings mean changed results (images skipped, fewer frames, a mapping retried): one
    line each on the terminal too, not only in the log."""

    def __init__(self, terminal: int):
        super().__init__(logging.WARNING)
        self.terminal = terminal

    def emit(self, record: logging.LogRecord) -> None:
        os.write(self.terminal, f"warning: {record.getMessage()}\n".encode())


# A full or read-only disk is the user's to fix, like bad input: one line, not a traceback.
DISK_ERRORS = {errno.ENOSPC: "free space there or point the results elsewhere",
               errno.EDQUOT: "free space there or point the results elsewhere",
               errno.EROFS: "run the workflow in a writable directory",
               errno.EIO: "check the disk (free space, errors) and rerun"}


# Libraries that wrap a disk error (pyarrow, image writers) keep only its message.
DISK_MESSAGES = {os.strerror(code): code for code in DISK_ERRORS}


def _disk_error(err: BaseException) -> str | None:
    """The one line for a full or read-only disk anywhere in ``err``'s chain, else None."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        code = getattr(err, "errno", None)
        if code in DISK_ERRORS:
            where = getattr(err, "filename2", None) or getattr(err, "filename", None) or "output"
            return f"{where}: {err.strerror or os.strerror(code)}; {DISK_ERRORS[code]}"
        code = next((c for text, c in DISK_MESSAGES.items() if text in str(err)), None)
        if code is not None:  # the message is all that is left; it names the file
            return f"{str(err).splitlines()[0]}; {DISK_ERRORS[code]}"
        err = err.__cause__ or err.__context__
    return None


def _native_note(log: Path | None) -> str:
    """Where COLMAP's own output is, when it wrote any (an abort's trace is there)."""
    if log is None:
        return ""
    native = native_log(log)
    return f" (COLMAP's output: {native})" if native.exists() and native.stat().st_size else ""


def run_stage(log: Path | None, stage: Callable[[], object]) -> int:
    """Run one stage with its output in ``log``; bad input is one line on the terminal too.

    Exit codes are the same for every stage: 0, or 2 for bad input.
    """
    terminal = _redirect_output(log)
    _log_to_stderr()
    if log is not None:
        logger.addHandler(_TerminalWarnings(terminal))
    try:
        stage()
    except Exception as err:  # only bad input and disk errors become a line; the rest re-raise
        if not isinstance(err, InputError):
            disk = _disk_error(err)
            if disk is None:
                raise
            err = disk
        message = f"error: {err}{_native_note(log)}\n"
        sys.stderr.write(message)
        sys.stderr.flush()
        if log is not None:
            os.write(terminal, message.encode())
        return 2
    return 0
