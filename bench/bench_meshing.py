"""The meshes of a finished workflow: each mesher on every run's raw and validated points, the
F-score of every repaired run's validated mesh against its raw run's raw mesh, and what the
mesh jobs cost beside the rest of the workflow (from Snakemake's benchmark files).

The tables in docs/meshing.md come from here: run the workflow (``make demo`` for the square,
or any config), then

    .venv/bin/python bench/bench_meshing.py [--results results]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from semval.meshing import MESHERS
from semval.runs import base_run, is_repaired

SHOWN = ["fscore", "precision", "recall", "accuracy", "completeness", "free_space_share", "area"]


def mesh_tables(results: Path) -> pd.DataFrame:
    tables = [pd.read_parquet(p) for p in sorted(results.glob("*/runs/*/mesh.parquet"))]
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()


def repair_gains(scores: pd.DataFrame) -> pd.DataFrame:
    """Per repaired run and mesher: its validated mesh's F-score against its raw run's raw mesh."""
    rows = []
    for (scene, run), group in scores.groupby(["scene", "run"]):
        if not is_repaired(run):
            continue
        base = scores[(scores.scene == scene) & (scores.run == base_run(run)) & (scores.stage == "raw")]
        for mesher in MESHERS:
            repaired = group[(group.stage == "validated") & (group.mesher == mesher)].fscore
            raw = base[base.mesher == mesher].fscore
            if len(repaired) and len(raw):
                rows.append({"scene": scene, "run": run, "mesher": mesher, "raw_fscore": raw.iloc[0],
                             "repaired_validated_fscore": repaired.iloc[0],
                             "ratio": repaired.iloc[0] / raw.iloc[0] if raw.iloc[0] else float("inf")})
    return pd.DataFrame(rows)


def job_seconds(results: Path) -> pd.DataFrame:
    """Wall seconds per rule, summed over its jobs (Snakemake's benchmark files)."""
    rows = []
    for path in [*results.glob("*/benchmarks/*.tsv"), *results.glob("benchmarks/*.tsv")]:
        rows.append({"rule": path.stem.split("-")[0], "s": float(pd.read_csv(path, sep="\t").s.iloc[0])})
    frame = pd.DataFrame(rows)
    return frame.groupby("rule").s.agg(["sum", "count"]).sort_values("sum", ascending=False) if len(frame) else frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("results"))
    args = parser.parse_args()
    scores = mesh_tables(args.results)
    if scores.empty:
        raise SystemExit(f"{args.results}: no mesh.parquet (run the workflow with meshing.enabled first)")
    present = [c for c in SHOWN if scores[c].notna().any()]
    print(scores[["scene", "run", "stage", "mesher", *present]].round(3).to_markdown(index=False))
    gains = repair_gains(scores)
    if len(gains) and gains.raw_fscore.notna().any():
        print("\nRepaired run's validated mesh against its raw run's raw mesh (F-score):")
        print(gains.round(2).to_markdown(index=False))
    seconds = job_seconds(args.results)
    if len(seconds):
        total = seconds["sum"].sum()
        mesh = seconds["sum"].get("mesh", 0.0)
        print(f"\nmesh jobs: {mesh:.1f} s of {total:.1f} s summed job wall time ({mesh / total:.1%}), "
              f"{int(seconds['count'].get('mesh', 0))} jobs")


if __name__ == "__main__":
    main()
