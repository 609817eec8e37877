"""What the validators cost on correct models and find on folded ones, measured against GT.

For every finished run of every scene with ground truth in ``--configs`` (the demo square,
the Strecha examples), the validate stage is run again (``semval.validation.stage.validate_run``,
into a scratch folder; the workflow's results are only read) once per variant of the
``validation`` config block, and its observation table is scored as ``score_run`` scores it.
Printed per run and variant, for each validator and ``validated``: the share of the run's
GT-correct points it removes (on a correct model every one is a good point lost) and, where
the run has GT-erroneous points, precision and recall. One table shows the trade-off: false
removal on the real scenes beside fold recall on the square.

With ``--camvid RUN`` (a finished run of ``config/examples/camvid.yaml``) the same is done
for a real street without GT cameras but with GT labels: the run is validated once with the
network's label maps and once with CamVid's GT labels (mapped to Cityscapes ids), and each
validator's removed points are compared point by point (P and R of the network-label
removals against the GT-label ones).

    .venv/bin/python bench/bench_precision.py --configs config/config.yaml \
        config/examples/strecha-herzjesu.yaml config/examples/strecha-fountain.yaml
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import cv2  # (before pycolmap: see semval/__init__.py)
import numpy as np
import pandas as pd
import yaml

from semval.classes import UNLABELLED_ID
from semval.evaluation.ground_truth import load_ground_truth
from semval.evaluation.options import EvaluationOptions
from semval.evaluation.scoring import run_image_sizes, score_observations
from semval.semantics.config import scene_segmentation
from semval.sfm.mapping import load_model
from semval.stages import VALIDATORS
from semval.validation.points import effective_drop, point_codes
from semval.validation.stage import ValidateFiles, ValidationOptions, ValidationOutputs, validate_run

ROOT = Path(__file__).resolve().parents[1]

# name -> overrides of the validation block (the schema fills the rest).
VARIANTS: dict[str, dict] = {
    "default": {},
    "no carving": {"occlusion_min_support": None},
    "coarse cells": {"surface_cell_fraction": 0.05},
    "coarse, no carving": {"surface_cell_fraction": 0.05, "occlusion_min_support": None},
    "every label votes": {"label_boundary_fraction": 0},
    "seed sky rule": {"sky_min_triangulation_deg": None},
    "seed occlusion rule": {"surface_cell_fraction": 0.05, "occlusion_min_support": None,
                            "occlusion_min_fraction": None, "occlusion_tolerance_fraction": 0.02},
}


def scene_runs(config_path: Path, results: Path, config_root: Path, pattern: str):
    """(scene, run folder, GT path, segmentation block) of every finished run with GT."""
    config = yaml.safe_load(config_path.read_text())
    for scene, scene_cfg in config["scenes"].items():
        synthetic = results / scene / "synthetic" if "synthetic" in scene_cfg else None
        gt = synthetic / "gt_sparse" if synthetic else scene_cfg.get("ground_truth")
        if not gt:
            continue
        gt = Path(gt) if Path(gt).is_absolute() else config_root / gt
        for run_dir in sorted((results / scene / "runs").glob(pattern)):
            if (run_dir / "sparse").is_dir() and (run_dir / "reconstruction.json").is_file():
                yield scene, run_dir, gt, scene_segmentation(scene_cfg, synthetic)


def measure(scene: str, run_dir: Path, gt_path: Path, seg_cfg: dict, variant: dict, scratch: Path) -> dict:
    outputs = ValidationOutputs.in_folder(scratch / run_dir.name)
    validate_run(ValidateFiles.in_folder(scene, run_dir, run_dir.parents[1] / "labels"), outputs, seg_cfg,
                 ValidationOptions.from_config(variant))
    rec = load_model(run_dir / "sparse")
    obs = pd.read_parquet(outputs.observations)
    scores = score_observations(obs, load_ground_truth(gt_path), EvaluationOptions.from_config().max_reprojection_error,
                                run_image_sizes(rec)).set_index("stage")
    raw = scores.loc["raw"]
    row = {"points": int(raw.points), "gt_erroneous": int(raw.gt_erroneous_points)}
    for validator, stage in VALIDATORS.items():
        if stage in scores.index:
            s = scores.loc[stage]
            row[validator] = {"good_removed": float(s.gt_correct_removed_fraction),
                              "precision": float(s.precision), "recall": float(s.recall)}
    return row


# CamVid GT ids (Sky, Building, Pole, Road, Pavement, Tree, SignSymbol, Fence, Car, Pedestrian,
# Bicyclist, Unlabelled) -> Cityscapes trainIds, the inverse of ../shared/README.md's mapping.
CAMVID_TO_CITYSCAPES = np.full(256, UNLABELLED_ID, np.uint8)
CAMVID_TO_CITYSCAPES[:11] = [10, 2, 5, 0, 1, 8, 7, 4, 13, 11, 18]
CAMVID_LABELS = ROOT.parent / "shared" / "data" / "camvid-0016E5" / "labels"


def camvid_part(run_dir: Path, gt_labels: Path, variants: dict[str, dict], scratch: Path) -> dict:
    """Validators with the network's labels against the same with CamVid's GT labels."""
    labels = scratch / "gt-labels"
    labels.mkdir(parents=True)
    for path in sorted(gt_labels.glob("*.png")):
        cv2.imwrite(str(labels / path.name), CAMVID_TO_CITYSCAPES[cv2.imread(str(path), cv2.IMREAD_UNCHANGED)])
    sources = {"network": (run_dir.parents[1] / "labels", {"model": "cityscapes"}),
               "gt": (labels, {"masks": str(labels), "classes": "cityscapes"})}
    out = {}
    print(f"\nCamVid {run_dir.name}: points removed with the network's labels vs with GT labels")
    for name, variant in variants.items():
        tables = {}
        for source, (label_dir, seg_cfg) in sources.items():
            outputs = ValidationOutputs.in_folder(scratch / name / source)
            validate_run(ValidateFiles.in_folder("camvid", run_dir, label_dir), outputs, seg_cfg,
                         ValidationOptions.from_config(variant))
            tables[source] = pd.read_parquet(outputs.observations)
        codes, ids = point_codes(tables["network"])
        row = {}
        for validator, stage in VALIDATORS.items():
            removed = {source: np.bincount(codes[~effective_drop(t, t[f"drop_{stage}"].to_numpy())],
                                           minlength=len(ids)) == 0 for source, t in tables.items()}
            both = int((removed["network"] & removed["gt"]).sum())
            row[validator] = {"network": float(removed["network"].mean()), "gt": float(removed["gt"].mean()),
                              "precision": both / max(int(removed["network"].sum()), 1),
                              "recall": both / max(int(removed["gt"].sum()), 1),
                              "network_only": float((removed["network"] & ~removed["gt"]).mean())}
        out[name] = row
        print(f"  {name:20s} {len(ids):,} points | " + "  ".join(
            f"{v} {r['network']:.2%} (GT labels {r['gt']:.2%}, P {r['precision']:.2f} R {r['recall']:.2f})"
            for v, r in row.items()), flush=True)
    return out


def summary(result: dict[str, dict]) -> list[str]:
    """Per variant and scene: good points removed (validated, and the worst single validator)
    over the correct runs, occlusion precision and recall over the folded ones."""
    lines = ["", "summary: per variant and scene, ranges over runs"]
    runs = {key: rows for key, rows in result.items() if key != "camvid"}
    variants = list(dict.fromkeys(v for rows in runs.values() for v in rows))
    scenes = list(dict.fromkeys(key.split("/")[0] for key in runs))
    for variant in variants:
        parts = []
        for scene in scenes:
            rows = [r[variant] for k, r in runs.items() if k.startswith(scene + "/") and variant in r]
            correct = [r for r in rows if r["gt_erroneous"] <= 0.01 * r["points"]]
            folded = [r for r in rows if r["gt_erroneous"] > 0.01 * r["points"]]
            if correct:
                combined = [r["combined"]["good_removed"] for r in correct]
                worst = max(r[v]["good_removed"] for r in correct for v in VALIDATORS if v in r)
                parts.append(f"{scene}: validated {min(combined):.2%}-{max(combined):.2%} "
                             f"(worst validator {worst:.2%})")
            folded_global = [r[variant] for k, r in runs.items()
                             if k.startswith(scene + "/global") and variant in r and r[variant] in folded]
            if folded_global:
                p = [r["occlusion"]["precision"] for r in folded_global]
                rc = [r["occlusion"]["recall"] for r in folded_global]
                parts.append(f"{scene} folded global runs: occlusion P {min(p):.2f}-{max(p):.2f} "
                             f"R {min(rc):.2f}-{max(rc):.2f}")
        lines.append(f"  {variant:20s} " + "; ".join(parts))
    return lines


def cell(entry: dict, with_scores: bool) -> str:
    text = f"{entry['good_removed']:6.2%}"
    if with_scores:
        p, r = entry["precision"], entry["recall"]
        text += f" P {p:.2f} R {r:.2f}" if p == p else " P  -   R 0.00"
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", type=Path, nargs="+", default=[ROOT / "config" / "config.yaml"])
    parser.add_argument("--results", type=Path, default=ROOT / "results")
    parser.add_argument("--config-root", type=Path, default=ROOT,
                        help="the workflow directory relative paths in the configs are resolved against")
    parser.add_argument("--runs", default="*", help="glob of run folder names (e.g. '*seed0')")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=JSON",
                        help='one more variant, e.g. \'fine=\\{"surface_cell_fraction": 0.025\\}\'')
    parser.add_argument("--camvid", type=Path, help="a finished CamVid run folder (results/camvid/runs/RUN)")
    parser.add_argument("--camvid-labels", type=Path, default=CAMVID_LABELS)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "bench_precision.json")
    args = parser.parse_args()
    variants = {name: VARIANTS[name] for name in args.variants}
    for extra in args.variant:
        name, _, block = extra.partition("=")
        variants[name] = json.loads(block)
    result: dict[str, dict] = {}
    validators = list(VALIDATORS)
    print("GT-correct points removed per validator (P, R against GT-erroneous points where a run has "
          "more than 1% of them)")
    with tempfile.TemporaryDirectory() as tmp:
        for config in args.configs:
            for scene, run_dir, gt, seg_cfg in scene_runs(config, args.results, args.config_root, args.runs):
                for name, variant in variants.items():
                    row = measure(scene, run_dir, gt, seg_cfg, variant, Path(tmp) / name)
                    result.setdefault(f"{scene}/{run_dir.name}", {})[name] = row
                    folded = row["gt_erroneous"] > 0.01 * row["points"]
                    cells = "  ".join(f"{v} {cell(row[v], folded)}" for v in validators if v in row)
                    print(f"{scene:18s} {run_dir.name:28s} {name:20s} {row['points']:6,} pts, "
                          f"{row['gt_erroneous']:6,} GT-err | {cells}", flush=True)
        print("\n".join(summary(result)))
        if args.camvid:
            result["camvid"] = camvid_part(args.camvid, args.camvid_labels, variants, Path(tmp) / "camvid")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    print("\n" + markdown_table(result))


def markdown_table(result: dict[str, dict]) -> str:
    """Per run and variant: each validator's share of the GT-correct points it removes, and on
    folded runs (over 1% GT-erroneous points) its precision and recall (docs/validators.md)."""
    validators = list(VALIDATORS)
    lines = ["| scene | run | variant | points | GT-erroneous | " + " | ".join(validators) + " |",
             "|---|---|---|---:|---:|" + "---|" * len(validators)]
    for key, rows in result.items():
        if key == "camvid":
            continue
        scene, run = key.split("/", 1)
        for name, row in rows.items():
            folded = row["gt_erroneous"] > 0.01 * row["points"]
            cells = [cell(row[v], folded).strip() if v in row else "-" for v in validators]
            lines.append(f"| {scene} | {run} | {name} | {row['points']:,} | {row['gt_erroneous']:,} | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
