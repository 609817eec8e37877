"""``results/report/index.html``: one self-contained page (figures as base64 PNG), one section per scene.

Sections of every scene, in order (each one present even when its inputs are missing, with
a line saying why): statistics tables (:func:`semval.report.tables_by_scene`), top-down
views of each run (raw vs validated), the match matrix, class histograms, GT scoring
(erroneous fraction per stage, per-validator precision/recall), run variability, ranking.
Figures are also written as PNG under ``figures/{scene}/``.

Files read, by the workflow's layout under ``results/``: ``statistics.parquet``,
``{scene}/database.db``, ``{scene}/class_fractions.parquet``,
``{scene}/runs/{run}/{sparse/,observations.parquet,scoring.parquet}``,
``{scene}/comparison/{pairs,ranking}.parquet``.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import pandas as pd

from semval import logger
from semval.io import write_text
from semval.report.tables import STAGE_TITLES, _format, tables_by_scene

SECTIONS = ("registration", "tables", "top-down", "matches", "gating", "classes", "ground-truth", "variability",
            "ranking")

# Columns of the gated-vs-ungated comparison (raw rows of statistics.parquet).
GATING_COMPARISON = ("registered_images", "points", "gt_median_centre_error", "gt_fraction_within",
                     "gt_erroneous_fraction")
STYLE = ("body{font-family:sans-serif;margin:2em;max-width:90em}table{border-collapse:collapse;"
         "margin-bottom:1.5em}td,th{border-bottom:1px dashed #999;padding:.3em .8em;text-align:right}"
         "th:first-child,td:first-child{text-align:left}caption{font-weight:bold;padding:.5em}"
         "img{max-width:100%;border:1px solid #ddd;margin:.5em 0}.note{color:#666}")


def _table_html(table: pd.DataFrame, caption: str = "", index: bool = True) -> str:
    frame = table if index else table.set_index(table.columns[0])
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in [frame.index.name or "", *frame.columns])
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(v if isinstance(v, str) else _format(v))}</td>"
                         for v in [str(label), *values]) + "</tr>"
        for label, values in zip(frame.index, frame.to_numpy().tolist()))
    cap = f"<caption>{html.escape(caption)}</caption>" if caption else ""
    return f"<table>{cap}<tr>{head}</tr>{body}</table>"


def _img(data: bytes, alt: str) -> str:
    return (f"<img alt='{html.escape(alt)}' src='data:image/png;base64,"
            f"{base64.b64encode(data).decode()}'>")


def _note(text: str) -> str:
    return f"<p class='note'>{html.escape(text)}</p>"


def _read(path: Path) -> pd.DataFrame | None:
    return pd.read_parquet(path) if Path(path).exists() else None


def scene_runs(results: Path, scene: str, statistics: pd.DataFrame | None) -> list[str]:
    if statistics is not None and len(statistics):
        runs = statistics[statistics.scene == scene].run.unique().tolist()
        if runs:
            return sorted(runs)
    runs_dir = Path(results) / scene / "runs"
    return sorted(p.name for p in runs_dir.iterdir() if p.is_dir()) if runs_dir.is_dir() else []


def scene_section(results: Path, scene: str, statistics: pd.DataFrame | None, figures: Path) -> str:
    """The HTML of one scene's section (figures written under ``figures/{scene}/``)."""
    from semval.evaluation.compare import top_run_verdict, variability_matrix, variability_table
    from semval.report import figures as fg
    from semval.sfm.mapping import load_model

    results, out = Path(results), Path(figures) / scene
    scene_dir = results / scene
    runs = scene_runs(results, scene, statistics)
    parts = [f"<section id='scene-{html.escape(scene)}'><h2>Scene <code>{html.escape(scene)}</code></h2>"]

    def heading(key: str, title: str) -> None:
        parts.append(f"<h3 id='{html.escape(scene)}-{key}'>{html.escape(title)}</h3>")

    heading("registration", "Registration verdict: which images each run mis-registered")
    verdicts = {run: t for run in runs if (t := _read(scene_dir / "runs" / run / "registration.parquet")) is not None}
    if verdicts:
        parts.append(_table_html(verdict_table(verdicts), "Per run: registered images, images the verdict "
                                 "suspects (groups of mutually consistent images other than the largest), and "
                                 "with ground truth the images really off", index=False))
    else:
        parts.append(_note("no registration verdicts"))

    heading("tables", "Reconstruction statistics")
    frame = statistics[statistics.scene == scene] if statistics is not None else None
    if frame is not None and len(frame):
        for _, stage, table in tables_by_scene(frame):
            parts.append(_table_html(table, f"{STAGE_TITLES.get(stage, stage)} ({stage})"))
    else:
        parts.append(_note("no statistics rows for this scene"))

    heading("top-down", "Top-down views: raw vs validated")
    shown = 0
    for run in runs:
        obs_path = scene_dir / "runs" / run / "observations.parquet"
        if not obs_path.exists():
            continue
        obs = pd.read_parquet(obs_path)
        model = scene_dir / "runs" / run / "sparse"
        rec = load_model(model) if model.is_dir() else None
        data = fg.save_png(fg.top_down_figure(obs, rec, f"{scene} / {run}"), out / f"topdown-{run}.png")
        parts.append(_img(data, f"top-down view of {run}"))
        shown += 1
    if not shown:
        parts.append(_note("no observation tables (failed or missing runs)"))

    heading("matches", "Match matrix")
    database = scene_dir / "database.db"
    if database.exists():
        names, matrix = fg.match_matrix(database)
        parts.append(_img(fg.save_png(fg.match_matrix_figure(names, matrix, f"{scene}: verified matches"),
                                      out / "matches.png"), "match matrix"))
    else:
        parts.append(_note("no database"))

    heading("gating", "Semantic match gating: matches before and after, gated vs ungated runs")
    gating_pairs = _read(scene_dir / "gating_pairs.parquet")
    if gating_pairs is not None and len(gating_pairs):
        parts.append(gating_html(scene, gating_pairs, _read(scene_dir / "gating.parquet"), frame, out))
    else:
        parts.append(_note("no gated runs (runs.gating has no 'semantic')"))

    heading("classes", "Class histogram")
    fractions = _read(scene_dir / "class_fractions.parquet")
    if fractions is not None:
        parts.append(_img(fg.save_png(fg.class_histogram_figure(fractions, f"{scene}: classes"),
                                      out / "classes.png"), "class histogram"))
    else:
        parts.append(_note("no class fractions"))

    heading("ground-truth", "Ground truth: erroneous points and validators' precision / recall")
    scoring = [t for run in runs if (t := _read(scene_dir / "runs" / run / "scoring.parquet")) is not None]
    if scoring:
        scores = pd.concat(scoring, ignore_index=True)
        fractions_table = scores.pivot(index="stage", columns="run", values="gt_erroneous_fraction")
        fractions_table = fractions_table.reindex(list(dict.fromkeys(scores.stage)))
        fractions_table.index.name = "Stage"
        parts.append(_table_html(fractions_table, "Fraction of GT-erroneous points per stage"))
        validators = scores[scores.validator.notna()][
            ["run", "validator", "flagged_points", "true_positives", "precision", "recall", "f1"]]
        parts.append(_table_html(validators, "Validators against GT-erroneous points (raw model)",
                                 index=False))
        parts.append(_img(fg.save_png(fg.precision_recall_figure(scores, f"{scene}: validators"),
                                      out / "precision_recall.png"), "precision and recall"))
    else:
        parts.append(_note("this scene has no ground truth"))

    heading("variability", "Run variability")
    pairs = _read(scene_dir / "comparison" / "pairs.parquet")
    if pairs is not None and len(pairs):
        parts.append(_table_html(variability_table(pairs), "Per run: median relative centre error "
                                 "to the other runs (after similarity alignment)", index=False))
        parts.append(_table_html(variability_matrix(pairs, "shared_images"), "Shared registered images"))
        parts.append(_img(fg.save_png(fg.variability_heatmap(variability_matrix(pairs),
                                                              f"{scene}: run variability"),
                                      out / "variability.png"), "run variability heatmap"))
    else:
        parts.append(_note("fewer than two runs to compare"))

    heading("ranking", "Run ranking (no ground truth used)")
    ranking = _read(scene_dir / "comparison" / "ranking.parquet")
    if ranking is not None and len(ranking):
        cols = ["rank", "run", "suspected_misregistered_images", "score", "registered_fraction",
                "violation_fraction", "occluded_fraction", "flagged_fraction", "gt_fraction_within",
                "gt_images_off", "gt_median_centre_error", "gt_best"]
        parts.append(_table_html(ranking.reindex(columns=cols),
                                 "runs with suspected mis-registered images rank last; score = registered "
                                 "fraction x (1 - violation fraction) x (1 - occluded fraction); runs sharing "
                                 "a rank are a tie (scores within evaluation.score_tie_tolerance)", index=False))
        verdict = top_run_verdict(ranking)
        if verdict is not None:
            parts.append(f"<p>Top-ranked run is the GT-best run: <b>{html.escape(verdict)}</b></p>")
    else:
        parts.append(_note("no ranking"))
    parts.append("</section>")
    return "\n".join(parts)


def verdict_table(verdicts: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """One row per run (a repaired run right after its base run): the verdict in words."""
    rows = []
    for run in sorted(verdicts, key=lambda r: (r.removesuffix("-repaired"), r.endswith("-repaired"))):
        table = verdicts[run]
        registered = table[table.registered]
        suspected = registered[registered.misregistered]
        row = {"run": run, "registered": f"{len(registered)} of {len(table)}",
               "image groups": registered.group.nunique(),
               "suspected mis-registered": f"{len(suspected)}" + (" (ambiguous: tied groups)"
                                                                  if (suspected.verdict == "ambiguous").any() else ""),
               "which": _name_ranges(suspected.image_name.tolist(), table.image_name.tolist())}
        if "gt_misregistered" in table:
            row["really off (GT)"] = int(registered.gt_misregistered.sum())
        row["state"] = ("folded: images in several groups" if len(suspected)
                        else "failed" if registered.empty else "consistent")
        rows.append(row)
    return pd.DataFrame(rows)


def _name_ranges(names: list[str], everything: list[str]) -> str:
    """The suspected images as runs of consecutive scene images: ``a..b, c, d..e``."""
    order = sorted(everything)
    chosen = set(names)
    runs, current = [], []
    for name in order:
        if name in chosen:
            current.append(name)
        elif current:
            runs.append(current)
            current = []
    if current:
        runs.append(current)
    return ", ".join(r[0] if len(r) == 1 else f"{r[0]}..{r[-1]}" for r in runs)


def gating_comparison(statistics: pd.DataFrame) -> pd.DataFrame:
    """Per mapper and seed: the raw figures of the ungated and the gated run side by side."""
    raw = statistics[statistics.stage == "raw"]
    cols = [c for c in GATING_COMPARISON if c in raw.columns]
    table = raw.pivot_table(index=["mapper", "seed"], columns="gating", values=cols, aggfunc="first")
    table.columns = [f"{value} ({gating})" for value, gating in table.columns]
    ordered = [f"{c} ({g})" for c in cols for g in ("none", "semantic") if f"{c} ({g})" in table.columns]
    return table[ordered].reset_index()


def gating_html(scene: str, pairs: pd.DataFrame, stats: pd.DataFrame | None,
                statistics: pd.DataFrame | None, out: Path) -> str:
    """Match matrices before/after gating, the gating statistics and the run comparison."""
    from semval.report import figures as fg
    from semval.sfm.gating import match_matrices

    before, after = match_matrices(pairs)
    parts = []
    for name, matrix in (("before", before), ("after", after)):
        figure = fg.match_matrix_figure(list(matrix.index), matrix.to_numpy(), f"{scene}: inliers {name} gating")
        parts.append(_img(fg.save_png(figure, out / f"matches-{name}-gating.png"), f"match matrix {name} gating"))
    if stats is not None and len(stats):
        parts.append(_table_html(stats.T.rename(columns=lambda c: "value"), "Gating statistics"))
    if statistics is not None and "gating" in statistics.columns and statistics.gating.nunique() > 1:
        parts.append(_table_html(gating_comparison(statistics), "Gated vs ungated runs (raw models)",
                                 index=False))
    return "\n".join(parts)


def build_report(results: Path, output: Path, figures: Path, statistics: Path, scenes: list[str]) -> Path:
    """Write the self-contained report and its PNG figures; return the report's path.

    Every file read under ``results`` is an input of the ``report`` rule.
    """
    results = Path(results)
    stats = _read(statistics)
    index = "".join(f"<li><a href='#scene-{html.escape(s)}'>{html.escape(s)}</a></li>" for s in scenes)
    body = [scene_section(results, scene, stats, Path(figures)) for scene in scenes]
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>semval report</title>"
            f"<style>{STYLE}</style></head><body><h1>semval report</h1><ul>{index}</ul>\n"
            + "\n".join(body) + "</body></html>")
    Path(figures).mkdir(parents=True, exist_ok=True)
    write_text(Path(output), page)
    logger.info("%s", output)
    return Path(output)


def ranking_summary(results: Path = Path("results"), report: Path | None = None) -> str:
    """The lines ``make demo`` ends with: the report's path and every scene's run ranking."""
    from semval.evaluation.compare import ranking_text

    results = Path(results)
    report = report or results / "report" / "index.html"
    tables = [pd.read_parquet(p) for p in sorted(results.glob("*/comparison/ranking.parquet"))]
    lines = [f"report: {report}" + ("" if report.exists() else " (not written yet)")]
    if tables:
        lines.append(ranking_text(pd.concat(tables, ignore_index=True)))
    else:
        lines.append("no run rankings yet")
    return "\n".join(lines)
