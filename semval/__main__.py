"""Command line of the workflow's stages: ``python -m semval STAGE ...``.

Each Snakemake rule calls one subcommand, and each subcommand calls one function of the
package. ``--log FILE`` sends everything the stage prints, COLMAP's glog output included,
to FILE; a bad-input error is also printed as one line on the terminal.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

import semval  # noqa: F401  (import order: cv2 before pycolmap)
from semval.io import InputError


def _redirect_output(log: Path | None) -> int:
    """Point fds 1 and 2 at ``log`` (so C++ logging lands there too); return the old stderr."""
    saved = os.dup(2)
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
    return saved


def _json(text: str) -> dict:
    return json.loads(text) if text else {}


def cmd_synthesize(args) -> None:
    from semval.synthetic import SyntheticOptions, render_scene

    render_scene(SyntheticOptions.from_config(_json(args.options)), args.output,
                 progress=lambda i, n: print(f"[synthesize] rendered {i}/{n} images", flush=True))


def cmd_ingest(args) -> None:
    from semval.ingest import ingest_scene

    ingest_scene(args.scene, _json(args.scene_config), args.images, args.manifest, args.synthetic)


def cmd_features(args) -> None:
    from semval.sfm import features_stage

    features_stage(args.scene, _json(args.scene_config), args.images, args.manifest,
                   args.database, args.summary, args.synthetic, args.threads)


def cmd_reconstruct(args) -> None:
    from semval.sfm import reconstruct_stage

    reconstruct_stage(args.database, args.images, args.output, args.result, args.mapper,
                      args.seed, args.threads)


def cmd_statistics(args) -> None:
    from semval.statistics import run_statistics

    run_statistics(args.scene, args.run, args.model, args.result, args.output, args.stage_tables,
                   args.gating, args.scoring)


def cmd_segment(args) -> None:
    from semval.labels import segment_stage

    segment_stage(_json(args.segmentation), args.images, args.manifest, args.chunk, args.chunks,
                  args.scene_dir, args.output, args.threads)


def cmd_class_fractions(args) -> None:
    from semval.labels import merge_stage

    merge_stage(args.tables, args.output)


def cmd_validate(args) -> None:
    from dataclasses import fields

    from semval.validation import ValidationOptions, validate_run

    # Thresholds not given on the command line keep ValidationOptions' defaults (one source).
    options = ValidationOptions(**{f.name: getattr(args, f.name) for f in fields(ValidationOptions)
                                   if hasattr(args, f.name)})
    validate_run(args.scene, args.run, args.model, args.result, args.labels, _json(args.segmentation),
                 args.run_dir, options)


def cmd_aggregate(args) -> None:
    from semval.report import aggregate

    aggregate(args.tables, args.output, args.markdown, args.html)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m semval", description=__doc__)
    parser.add_argument("--log", type=Path, default=None, help="file receiving all output")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("synthesize", help="render the synthetic square")
    p.add_argument("--options", default="{}", help="the scene's `synthetic:` block as JSON")
    p.add_argument("--output", type=Path, required=True)
    p.set_defaults(func=cmd_synthesize)

    p = sub.add_parser("ingest", help="copy/extract a scene's images and write the manifest")
    p.add_argument("--scene", required=True)
    p.add_argument("--scene-config", default="{}")
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--synthetic", type=Path, default=None)
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser("features", help="SIFT features and matching into database.db")
    p.add_argument("--scene", required=True)
    p.add_argument("--scene-config", default="{}")
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--database", type=Path, required=True)
    p.add_argument("--summary", type=Path, required=True)
    p.add_argument("--synthetic", type=Path, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(func=cmd_features)

    p = sub.add_parser("reconstruct", help="one seeded mapping run")
    p.add_argument("--database", type=Path, required=True)
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--result", type=Path, required=True)
    p.add_argument("--mapper", required=True)
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser("statistics", help="the run's statistics table")
    p.add_argument("--scene", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--result", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--gating", default="none", help="the run's mapping variant")
    p.add_argument("--scoring", type=Path, default=None, help="the run's GT scoring table")
    p.add_argument("stage_tables", type=Path, nargs="*", help="rows of the validated stages")
    p.set_defaults(func=cmd_statistics)

    p = sub.add_parser("segment", help="label one chunk of a scene's images")
    p.add_argument("--segmentation", default="{}", help="the scene's segmentation block as JSON")
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--chunk", type=int, required=True)
    p.add_argument("--chunks", type=int, required=True, help="chunks planned for the scene")
    p.add_argument("--scene-dir", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(func=cmd_segment)

    p = sub.add_parser("class-fractions", help="merge a scene's chunk tables")
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("tables", type=Path, nargs="+")
    p.set_defaults(func=cmd_class_fractions)

    p = sub.add_parser("validate", help="labelled observations, validators, corrected models")
    p.add_argument("--scene", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--result", type=Path, required=True)
    p.add_argument("--labels", type=Path, required=True)
    p.add_argument("--segmentation", default="{}")
    p.add_argument("--run-dir", type=Path, required=True)
    unset = argparse.SUPPRESS  # the config's validation block; defaults are ValidationOptions'
    p.add_argument("--min-track-length", type=int, default=unset)
    p.add_argument("--occlusion-tolerance-fraction", type=float, default=unset)
    p.add_argument("--reprojection-point-threshold", type=float, default=unset)
    p.add_argument("--outlier-z", type=float, default=unset)
    p.add_argument("--occlusion-min-fraction", type=float, default=unset,
                   help="flag a point when this share of its observations is occluded")
    p.add_argument("--surface-cell-fraction", type=float, default=unset)
    p.add_argument("--any-occluded-observation", dest="occlusion_min_fraction", action="store_const",
                   const=None, default=unset, help="the seed's rule: one occluded observation flags the point")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("aggregate", help="all runs' tables and the statistics report")
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--markdown", type=Path, required=True)
    p.add_argument("--html", type=Path, required=True)
    p.add_argument("tables", type=Path, nargs="*")
    p.set_defaults(func=cmd_aggregate)
    return parser


# A full or read-only disk is the user's to fix, like bad input: one line, not a traceback.
DISK_ERRORS = {errno.ENOSPC: "free space there or point the results elsewhere",
               errno.EDQUOT: "free space there or point the results elsewhere",
               errno.EROFS: "run the workflow in a writable directory"}


def run_stage(log: Path | None, stage: Callable[[], object]) -> int:
    """Run one stage with its output in ``log``; bad input is one line on the terminal too.

    Every stage entry point (this module's and ``python -m semval.<module>``'s) goes through
    here, so exit codes and error lines are the same everywhere: 0, or 2 for bad input.
    """
    terminal = _redirect_output(log)
    try:
        stage()
    except (InputError, OSError) as err:
        if not isinstance(err, InputError):
            if err.errno not in DISK_ERRORS:
                raise
            err = f"{err.filename2 or err.filename or 'output'}: {err.strerror}; {DISK_ERRORS[err.errno]}"
        message = f"error: {err}\n"
        sys.stderr.write(message)
        sys.stderr.flush()
        if log is not None:
            os.write(terminal, message.encode())
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_stage(args.log, lambda: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
