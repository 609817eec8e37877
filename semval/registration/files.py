"""The registration and repair stages' files, in a module with no heavy imports (the
command line builds their flags from these fields, semval.stage_files)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from semval.stage_files import path_field, value_field


@dataclass(frozen=True, kw_only=True)
class CaptureOrderFiles:
    """A scene's matched database and images, and what its capture order is said to be."""

    scene: str = value_field("the scene's name")
    source: str = value_field("where the images came from", choices=("images", "video", "synthetic"))
    matching: str = value_field("how the scene was matched", choices=("exhaustive", "sequential"))
    order: str = value_field("the scene's `order:` (auto: decide from evidence)")
    database: Path = path_field("the scene's matched database")
    images: Path = path_field("the scene's ingested images (EXIF times)")
    output: Path = path_field("capture_order.json (written)")


@dataclass(frozen=True, kw_only=True)
class RegistrationFiles:
    """What the registration stage reads and writes for one run."""

    scene: str = value_field("the scene's name")
    run: str = value_field("the run's id")
    database: Path = path_field("the database the run was mapped from")
    model: Path = path_field("the run's raw model")
    reprojection: Path = path_field("the run's reprojection_images.parquet")
    observations: Path = path_field("the run's observations.parquet")
    capture_order: Path = path_field("the scene's capture_order.json")
    table: Path = path_field("registration.parquet: the per-image verdict")
    pairs: Path = path_field("registration_pairs.parquet: the pair evidence")
    groups: Path = path_field("registration.json: the image groups and their corrections")
    ground_truth: Path | None = path_field("GT model (adds the gt_* columns)", optional=True)
    raw_model: Path | None = path_field("a repaired run's raw model (adds repair_shift, moved_by_repair)",
                                        optional=True)
    raw_table: Path | None = path_field("a repaired run's raw registration.parquet (its reference group)",
                                        optional=True)

    def verdict(self) -> tuple[Path, Path, Path]:
        return self.table, self.pairs, self.groups


@dataclass(frozen=True, kw_only=True)
class RepairFiles:
    """What the repair stage reads (a run and its verdict) and writes (``{run}-repaired``)."""

    database: Path = path_field("the database the run was mapped from")
    images: Path = path_field("the scene's ingested images")
    model: Path = path_field("the run's raw model")
    result: Path = path_field("the run's reconstruction.json")
    registration: Path = path_field("the run's registration.parquet")
    pairs: Path = path_field("the run's registration_pairs.parquet")
    groups: Path = path_field("the run's registration.json")
    capture_order: Path = path_field("the scene's capture_order.json")
    output: Path = path_field("the repaired run's sparse/ model")
    output_result: Path = path_field("the repaired run's reconstruction.json")
    table: Path = path_field("repair.parquet: removed pairs and why")
    output_database: Path = path_field("the database the repaired run was made from")
    threads: int = value_field("mapping threads", type=int)

    def verdict(self) -> tuple[Path, Path, Path]:
        return self.registration, self.pairs, self.groups

    @classmethod
    def in_folders(cls, run: Path, repaired: Path, verdict: tuple[Path, Path, Path], database: Path,
                   images: Path, capture_order: Path, threads: int) -> RepairFiles:
        """The workflow's layout: the run's model and record in ``run``, its verdict's three
        files, the repaired run's in ``repaired``."""
        table, pairs, groups = verdict
        return cls(database=database, images=images, model=run / "sparse", result=run / "reconstruction.json",
                   registration=table, pairs=pairs, groups=groups, capture_order=capture_order,
                   output=repaired / "sparse", output_result=repaired / "reconstruction.json",
                   table=repaired / "repair.parquet", output_database=repaired / "database.db", threads=threads)
