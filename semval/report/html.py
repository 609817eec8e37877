"""``results/report/index.html``: one self-contained page (figures as base64 PNG), one section per scene.

Each scene opens with what a reader must know first: a sentence and a verdict panel (one row
per run, a repaired run right after its base run) saying which runs are folded or broken, how
many cameras are off, how many points are GT-erroneous before and after validation, and the
ranking. Then, in order (each present even when its inputs are missing, with a line saying
why): top-down views of every run, the stage funnel with what each validator does,
segmentation samples and label histograms, GT scoring, the meshes, run variability, the match matrix,
gating, the ranking's details. The full statistics tables are in ``statistics.html``.
Figures are also written as PNG under ``figures/{scene}/``.

Files read: ``statistics.parquet``, ``provenance.json`` and, per scene, the files of the
report rule's manifest (semval.report.inputs: each scene's files and each run's, by name),
nothing else; a file the manifest does not name is treated as absent.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd

from semval import logger
from semval.io import write_text
from semval.report.tables import format_number
from semval.runs import gated_twin, run_sort_key
from semval.stages import FUNNEL_LABELS, STAGES

# Columns of the gated-vs-ungated comparison (raw rows of statistics.parquet).
GATING_COMPARISON = ("registered_images", "points", "gt_median_centre_error", "gt_fraction_within",
                     "gt_erroneous_fraction")
GATING_TITLES = {"registered_images": "registered", "points": "points", "gt_median_centre_error":
                 "GT median centre error (m)", "gt_fraction_within": "GT within (fraction)",
                 "gt_erroneous_fraction": "GT-erroneous points (fraction)"}
SAMPLE_IMAGES = 4
STYLE = ("body{font-family:sans-serif;margin:1em 2em;max-width:96em;font-size:14px}"
         "h1{font-size:1.5em;margin:.2em 0}h2{font-size:1.3em;margin:.8em 0 .3em}h3{font-size:1.1em}"
         "table{border-collapse:collapse;margin-bottom:1em;display:block;max-width:100%;overflow-x:auto}"
         "td,th{border-bottom:1px dashed #999;"
         "padding:.2em .6em;text-align:right}th{background:#f2f2f2}"
         "th:first-child,td:first-child{text-align:left}caption{font-weight:bold;padding:.3em;text-align:left}"
         "img{max-width:100%;border:1px solid #ddd;margin:.4em 0}.note{color:#555}"
         "td.bad{background:#fbd5d5;font-weight:bold;text-align:left}td.warn{background:#fdf0c4;text-align:left}"
         "td.good{background:#d8f0d8;text-align:left}.lead{font-size:1.05em;margin:.3em 0 .5em}"
         "nav{margin:.2em 0}code{background:#f4f4f4}")


def _format(value) -> str:
    """A number as the statistics tables write it (:func:`semval.report.tables.format_number`),
    counts with separators, "-" where there is none."""
    if value is None or value is pd.NA or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)) or float(value).is_integer() and abs(value) >= 1:
        return f"{int(value):,}"
    return format_number(value)


def _table_html(frame: pd.DataFrame, caption: str = "", classes: pd.DataFrame | None = None) -> str:
    """A table of already formatted cells; ``classes`` (same shape) gives cells a CSS class."""
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in frame.columns)
    rows = []
    for i, values in enumerate(frame.itertuples(index=False)):
        cells = []
        for j, value in enumerate(values):
            css = classes.iat[i, j] if classes is not None else ""
            text = value if isinstance(value, str) else _format(value)
            cells.append(f"<td class='{css}'>{html.escape(text)}</td>" if css else f"<td>{html.escape(text)}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    cap = f"<caption>{html.escape(caption)}</caption>" if caption else ""
    return f"<table>{cap}<tr>{head}</tr>{''.join(rows)}</table>"


def _img(data: bytes, alt: str) -> str:
    return (f"<img alt='{html.escape(alt)}' src='data:image/png;base64,"
            f"{base64.b64encode(data).decode()}'>")


def _note(text: str) -> str:
    return f"<p class='note'>{html.escape(text)}</p>"


def _present(path: str | Path | None) -> Path | None:
    return Path(path) if path is not None and Path(path).exists() else None


def _read(path: Path | None) -> pd.DataFrame | None:
    return pd.read_parquet(path) if _present(path) is not None else None


def run_order(runs) -> list[str]:
    """Runs sorted by name with every repaired run right after its base run."""
    return sorted(runs, key=run_sort_key)


def scene_runs(inputs: dict, scene: str, statistics: pd.DataFrame | None) -> list[str]:
    """The scene's runs in the statistics table, else those of its manifest whose model exists."""
    if statistics is not None and len(statistics):
        runs = statistics[statistics.scene == scene].run.unique().tolist()
        if runs:
            return run_order(runs)
    return run_order(run for run, files in inputs["runs"].items() if Path(files["model"]).is_dir())


class SceneFiles:
    """The files of one scene's runs that the report reads (its manifest, ``inputs``), the
    tables loaded once."""

    def __init__(self, inputs: dict, scene: str, statistics: pd.DataFrame | None):
        self.scene, self.inputs = scene, inputs
        self.runs = scene_runs(inputs, scene, statistics)
        self.statistics = (statistics[statistics.scene == scene] if statistics is not None
                           else pd.DataFrame(columns=["run", "stage"]))
        self.ranking = _read(self.path("ranking"))
        self.verdicts = {run: t for run in self.runs if (t := _read(self.run_path(run, "registration"))) is not None}
        self.alignments = {run: json.loads(path.read_text()).get("gt_alignment") for run in self.runs
                           if (path := self.run_path(run, "alignment")) is not None}
        self._models: dict = {}
        order = self.path("capture_order")
        self.capture_order = json.loads(order.read_text()) if order is not None else None

    def path(self, name: str) -> Path | None:
        """The scene's file ``name`` (semval.report.inputs.SCENE_FILES...); None when it is not
        an input or not there."""
        return _present(self.inputs["files"].get(name))

    def run_path(self, run: str, name: str) -> Path | None:
        """The run's file ``name`` (semval.report.inputs.RUN_FILES...); None when it is not an
        input or not there."""
        return _present(self.inputs["runs"].get(run, {}).get(name))

    def model(self, run: str):
        """The run's raw model (None for a failed run), read once for every section."""
        if run not in self._models:
            from semval.sfm.mapping import load_model

            folder = self.run_path(run, "model")
            self._models[run] = load_model(folder) if folder is not None else None
        return self._models[run]

    def row(self, run: str, stage: str) -> pd.Series | None:
        rows = self.statistics[(self.statistics.run == run) & (self.statistics.stage == stage)]
        return rows.iloc[0] if len(rows) else None

    def alignment(self, run: str) -> dict | None:
        return self.alignments.get(run)


def _value(row: pd.Series | None, column: str):
    if row is None or column not in row.index:
        return None
    value = row[column]
    return None if value is None or value is pd.NA or (isinstance(value, float) and np.isnan(value)) else value


def _percent(value) -> str:
    return "-" if value is None or pd.isna(value) else f"{format_number(100 * float(value))}%"


def verdict_panel(files: SceneFiles) -> tuple[pd.DataFrame, pd.DataFrame, list[str]]:
    """One row per run in words and figures, the CSS class of each cell (the state cell red for
    a folded or failed run), and the scene's lead sentence parts."""
    rows, states = [], []
    ranking = files.ranking.set_index("run") if files.ranking is not None and len(files.ranking) else None
    shared = ranking["rank"].value_counts() if ranking is not None else pd.Series(dtype=int)
    for run in files.runs:
        raw, validated = files.row(run, "raw"), files.row(run, "validated")
        table = files.verdicts.get(run)
        status = _value(raw, "status") or "missing"
        registered = int(_value(raw, "registered_images") or 0)
        images = len(table) if table is not None else int(_value(raw, "images") or 0)
        row = {"run": run}
        suspected = table[table.registered & table.misregistered] if table is not None else None
        n_suspected = len(suspected) if suspected is not None else 0
        has_gt = table is not None and "gt_centre_error" in table and table["gt_centre_error"].notna().any()
        off = int((table.registered & table.gt_misregistered).sum()) if has_gt else None
        if status == "failed":
            state, css = f"failed: {_value(raw, 'reason') or 'nothing registered'}", "bad"
        elif n_suspected:
            state, css = f"folded: {n_suspected} images in another group", "bad"
        elif status == "partial":
            state, css = f"partial: {_value(raw, 'reason') or 'few images registered'}", "warn"
        elif off:
            state, css = f"{off} cameras off, not detected", "warn"
        else:
            state, css = "consistent", "good"
        model_seed, seed = _value(raw, "model_seed"), _value(raw, "seed")
        if model_seed is not None and seed is not None and int(model_seed) != int(seed):
            state = f"{state}; the model is from retry seed {int(model_seed)} (seed {int(seed)} registered too few)"
        if str(_value(raw, "repair") or "").startswith("repair rejected"):
            state = f"{state}; repair rejected: no repaired model was better, the raw model kept"
            css = "bad" if css == "bad" else "warn"
        row["verdict"] = state
        row["registered"] = f"{registered} of {images}"
        row["suspected mis-registered"] = (
            f"{n_suspected}: {_name_ranges(suspected.image_name.tolist(), table.image_name.tolist())}"
            if n_suspected else "0")
        row["moved by the repair"] = "-"  # a repaired run's images its repair moved from their raw places
        if table is not None and "moved_by_repair" in table:
            moved = table[table["moved_by_repair"]]
            row["moved by the repair"] = (
                f"{len(moved)}: {_name_ranges(moved.image_name.tolist(), table.image_name.tolist())}" if len(moved) else "0")
        classes = {"verdict": css}
        if has_gt:
            threshold = _value(raw, "gt_threshold") or (files.alignment(run) or {}).get("threshold")
            limit = f" (< {threshold:.3g} m)" if threshold else ""
            gt_images = int(table["gt_centre_error"].notna().sum() + (~table.registered).sum())
            within = int((table.registered & ~table.gt_misregistered & table.gt_centre_error.notna()).sum())
            row[f"GT cameras within{limit}"] = f"{within} of {gt_images}"
            classes[f"GT cameras within{limit}"] = "good" if within == gt_images else "bad" if off else "warn"
            errors = table.loc[table.registered, ["gt_centre_error", "gt_rotation_error_deg"]].dropna()
            if len(errors):
                p90 = errors.quantile(0.9)
                top = errors.max()
                row["centre error p90 / max (m)"] = f"{_format(p90.gt_centre_error)} / {_format(top.gt_centre_error)}"
                row["rotation error p90 / max (deg)"] = (f"{_format(p90.gt_rotation_error_deg)} / "
                                                         f"{_format(top.gt_rotation_error_deg)}")
            else:
                row["centre error p90 / max (m)"] = row["rotation error p90 / max (deg)"] = "-"
            row["GT-erroneous points raw -> validated"] = (f"{_percent(_value(raw, 'gt_erroneous_fraction'))} -> "
                                                         f"{_percent(_value(validated, 'gt_erroneous_fraction'))}")
        points = _value(raw, "points")
        removed = _value(validated, "points_removed")
        row["points removed by validation"] = (
            f"{_format(removed)} of {_format(points)} ({_percent(removed / points)})"
            if points and removed is not None else "-")
        if ranking is not None and run in ranking.index:
            rank = int(ranking.loc[run, "rank"])
            row["rank (no GT)"] = f"{rank}" + (" (tie)" if shared.get(rank, 0) > 1 else "")
        rows.append(row)
        states.append(classes)
    frame = pd.DataFrame(rows).fillna("-")
    css = pd.DataFrame([{c: s.get(c, "") for c in frame.columns} for s in states], columns=frame.columns)
    return frame, css, _lead(files, frame)


def _lead(files: SceneFiles, panel: pd.DataFrame) -> list[str]:
    """The scene's verdict in a few sentences."""
    if panel.empty:
        return ["No runs."]
    folded = panel[panel.verdict.str.startswith("folded")].run.tolist()
    failed = panel[panel.verdict.str.startswith("failed")].run.tolist()
    parts = [f"{len(folded)} of {len(panel)} runs folded ({', '.join(folded)})." if folded
             else f"No run of {len(panel)} is folded by the verdict."]
    if failed:
        parts.append(f"{len(failed)} failed ({', '.join(failed)}).")
    if files.capture_order is not None:
        parts.append(capture_order_sentence(files.capture_order))
    within = [c for c in panel.columns if c.startswith("GT cameras within")]
    if within:
        off = []
        for run, text in zip(panel.run, panel[within[0]]):
            if text != "-":
                good, total = (int(x) for x in text.split(" of "))
                if good < total:
                    off.append(f"{run} {total - good}")
        parts.append(f"Ground truth: cameras off in {len(off)} runs ({', '.join(off)})." if off
                     else "Ground truth: every run places every camera within the threshold.")
    if files.ranking is not None and len(files.ranking):
        from semval.evaluation.compare import top_run_verdict

        top = files.ranking[files.ranking["rank"] == files.ranking["rank"].min()].run.tolist()
        sentence = f"Ranked first without ground truth: {', '.join(top)}" + (" (a tie)" if len(top) > 1 else "") + "."
        verdict = top_run_verdict(files.ranking)
        if verdict is not None:
            sentence += f" Is that the GT-best run? {verdict}."
        parts.append(sentence)
    return parts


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


def funnel_table(files: SceneFiles) -> pd.DataFrame:
    """Per run: raw points and observations, what each validator removes from the raw model on
    its own, what the validated model (the three in sequence) keeps, and what the reprojection
    check flags."""
    rows = []
    for run in files.runs:
        raw = files.row(run, "raw")
        row = {"run": run, "raw points (observations)":
               f"{_format(_value(raw, 'points'))} ({_format(_value(raw, 'observations'))})"}
        for stage, name in FUNNEL_LABELS.items():
            stats = files.row(run, stage)
            if stage == "reprojection":
                row[f"{name}: points flagged"] = _format(_value(stats, "flagged_points"))
                continue
            row[f"{name}: removes points (obs.)"] = (f"{_format(_value(stats, 'points_removed'))} "
                                                      f"({_format(_value(stats, 'observations_removed'))})")
        validated = files.row(run, "validated")
        row["validated keeps points (obs.)"] = (f"{_format(_value(validated, 'points'))} "
                                                f"({_format(_value(validated, 'observations'))})")
        rows.append(row)
    return pd.DataFrame(rows)


class _Unknown(dict):
    def __missing__(self, key: str) -> str:
        return "?"


def validator_sentences(config: dict, scene: str, synthetic: Path | None) -> list[str]:
    """Each check's sentence (semval.stages, ``method``) with the thresholds this run used
    (the resolved config; ``synthetic``: a synthetic scene's rendered folder, whose masks
    label it)."""
    v = config.get("validation", {})
    groups = scene_groups(config, scene, synthetic)
    occluded = ("any one of its observations" if v.get("occlusion_min_fraction") is None
                else f"at least {v.get('occlusion_min_fraction', '?')} of its observations")
    values = _Unknown(v, dynamic=html.escape(", ".join(groups.get("dynamic", ())) or "none"), occluded=occluded)
    return [stage.method.format_map(values) for stage in STAGES if stage.method]


def scene_groups(config: dict, scene: str, synthetic: Path | None) -> dict[str, tuple[str, ...]]:
    """The class groups the scene's validators used (preset defaults or ``segmentation.groups``)."""
    from semval.semantics.config import SegmentationConfig, scene_segmentation

    scene_cfg = config.get("scenes", {}).get(scene)
    if scene_cfg is None:
        return {}
    block = scene_segmentation(scene_cfg, synthetic)
    return SegmentationConfig.from_mapping(block).label_space()[1]


def label_source(provenance: dict, scene: str) -> str:
    """Where the scene's labels came from, in words."""
    record = provenance.get("models", {}).get(scene)
    if record is None:
        return "label source not recorded"
    if "masks" in record:
        return f"labels imported from masks ({record['masks']})"
    return f"labels from the network {record.get('model')} ({record.get('file')})"


def segmentation_samples(images_dir: Path | None, labels_dir: Path | None, count: int = SAMPLE_IMAGES,
                         max_side: int = 480) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``count`` images spread over the scene with their label maps, reduced to ``max_side``."""
    from PIL import Image

    if labels_dir is None or images_dir is None or not labels_dir.is_dir() or not images_dir.is_dir():
        return []
    images = {p.stem: p for p in images_dir.iterdir() if not p.name.startswith(".")}
    maps = sorted(p for p in labels_dir.glob("*.png") if p.stem in images)
    chosen = [maps[int(i)] for i in np.unique(np.linspace(0, len(maps) - 1, min(count, len(maps))).round())] \
        if maps else []
    samples = []
    for path in chosen:
        with Image.open(images[path.stem]) as im, Image.open(path) as lab:
            step = max(1, int(np.ceil(max(im.size) / max_side)))
            picture = np.asarray(im.convert("RGB"))[::step, ::step]
            labels = np.asarray(lab)[::step, ::step]
        samples.append((images[path.stem].name, picture, labels))
    return samples


def capture_order_sentence(record: dict) -> str:
    """Which evidence of capture order the verdict rested on (capture_order.json), in words."""
    order, evidence = record["order"], record.get("evidence", {})
    if record.get("forced"):
        return f"Capture order: {order}, set by the scene's order key."
    if order == "none":
        cameras = evidence.get("exif_cameras", 0)
        why = (f"photos of {cameras} cameras, which no name or time order joins into one capture" if cameras > 1 else
               "no video, no sequential matching, no EXIF times that order the photos, and consecutive names are not "
               "markedly the strongest neighbours")
        return (f"Capture order: none found ({why}): a photo collection. Its groups "
                "come from a spanning forest of the strongest pairs that never joins images whose views "
                "conflict (registration.order_free, on by default; off: one group). Where copied facades are all the photos "
                "see, a fold can be better supported by the matches than the truth, and go unseen.")
    why = {"video": "frames of a video", "sequential": "sequential matching",
           "exif": ("EXIF capture times that never decrease in name order" if not evidence.get("time_ordered") else
                    f"EXIF capture times, in time order rather than name order: {_format(evidence.get('time_neighbour_share'))} "
                    f"of the images' strongest partners were taken just before or after them, against "
                    f"{_format(evidence.get('time_shuffled_share_mean'))} for a shuffled order"),
           "names": (f"consecutive names are the strongest neighbours: {_format(evidence.get('neighbour_share'))} of "
                     f"each image's strongest partners are its next or previous name, against "
                     f"{_format(evidence.get('shuffled_share_mean'))} for shuffled names")}[order]
    return f"Capture order: {order} ({why})."


@dataclass(frozen=True)
class SceneContext:
    """What a scene's sections are drawn from, loaded once: its files, every run's observation
    table and its points per label and stage, the provenance record, the figures' folder."""

    files: SceneFiles
    observations: dict[str, pd.DataFrame]
    counts: dict[str, pd.DataFrame]
    provenance: dict
    out: Path

    @classmethod
    def load(cls, inputs: dict, scene: str, statistics: pd.DataFrame | None, figures: Path,
             provenance: dict) -> SceneContext:
        from semval.report import figures as fg

        files = SceneFiles(inputs, scene, statistics)
        observations = {run: pd.read_parquet(path) for run in files.runs
                        if (path := files.run_path(run, "observations")) is not None}
        counts = {run: fg.point_label_counts(obs, (*FUNNEL_LABELS, "validated"))
                  for run, obs in observations.items() if len(obs)}
        return cls(files, observations, counts, provenance, Path(figures) / scene)

    @property
    def aligned(self) -> bool:
        return any(self.files.alignment(r) for r in self.files.runs)


def scene_section(inputs: dict, scene: str, statistics: pd.DataFrame | None, figures: Path,
                  provenance: dict) -> str:
    """The HTML of one scene's section (figures written under ``figures/{scene}/``): its files
    read once (SceneContext), then each section of SECTIONS in order, the verdict first."""
    context = SceneContext.load(inputs, scene, statistics, figures, provenance)
    verdict, *rest = SECTIONS
    parts = [f"<section id='scene-{html.escape(scene)}'><h2>Scene <code>{html.escape(scene)}</code></h2>",
             f"<div id='{html.escape(scene)}-{verdict.key}'>", verdict.body(context), "</div>"]
    for section in rest:
        parts += [f"<h3 id='{html.escape(scene)}-{section.key}'>{html.escape(section.heading(context))}</h3>",
                  section.body(context)]
    parts.append("</section>")
    return "\n".join(parts)


def verdict_html(context: SceneContext) -> str:
    files = context.files
    if not files.runs:
        return _note("no runs")
    panel, css, lead = verdict_panel(files)
    return "\n".join([f"<p class='lead'>{html.escape(' '.join(lead))}</p>",
                      _table_html(panel, "Verdict per run (a repaired run follows its base run; rank: the "
                                  "ranking below, computed without ground truth)", css)])


def top_down_html(context: SceneContext) -> str:
    from semval.report import figures as fg

    files, observations, out = context.files, context.observations, context.out
    parts = []
    for run, obs in observations.items():
        view = fg.top_down_scene(obs, files.model(run), files.verdicts.get(run), files.alignment(run),
                                 _read(files.run_path(run, "gt_points")))
        names = dict(zip(obs.label_id.astype(int), obs.label))
        figure = fg.top_down_figure(view, f"{files.scene} / {run}", names, fg.label_palette(obs))
        parts.append(_img(fg.save_png(figure, out / f"topdown-{run}.png"), f"top-down view of {run}"))
    return "\n".join(parts) or _note("no observation tables (failed or missing runs)")


def funnel_html(context: SceneContext) -> str:
    from semval.report import figures as fg

    files, counts, provenance, out = context.files, context.counts, context.provenance, context.out
    scene = files.scene
    parts = []
    if files.runs and len(files.statistics):
        parts.append(_table_html(funnel_table(files), "Points and observations per stage (full tables: "
                                 "statistics.html)"))
    parts.append("<ul>" + "".join(f"<li>{s}</li>" for s in validator_sentences(provenance.get("config", {}), scene,
                                                                              files.path("synthetic"))) + "</ul>")
    if counts:
        parts.append(_img(fg.save_png(fg.funnel_figure(counts, FUNNEL_LABELS, f"{scene}: points removed per "
                                                       "stage, by majority label"), out / "funnel.png"),
                          "points removed per stage and label"))
    else:
        parts.append(_note("no observation tables"))
    return "\n".join(parts)


def segmentation_html(context: SceneContext) -> str:
    from semval.report import figures as fg

    files, counts, provenance, out = context.files, context.counts, context.provenance, context.out
    scene = files.scene
    source = label_source(provenance, scene)
    parts = [f"<p>{html.escape(source)}.</p>"]
    fractions = _read(files.path("classes"))
    class_names = (dict(zip(fractions.class_id.astype(int), fractions.class_name)) if fractions is not None
                   else {})
    samples = segmentation_samples(files.path("images"), files.path("labels"))
    if samples:
        parts.append(_img(fg.save_png(fg.segmentation_samples_figure(samples, class_names, f"{scene}: images and "
                                                                     "their label maps", source),
                                      out / "segmentation.png"), "segmentation samples"))
    else:
        parts.append(_note("no images with label maps"))
    if fractions is not None:
        parts.append(_img(fg.save_png(fg.class_histogram_figure(fractions, f"{scene}: pixel classes of the "
                                                                "label maps", source), out / "classes.png"),
                          "class histogram"))
    else:
        parts.append(_note("no class fractions"))
    if counts:
        parts.append(_img(fg.save_png(fg.point_label_figure(counts, f"{scene}: 3D points by majority label"),
                                      out / "point_labels.png"), "3D points by label"))
    return "\n".join(parts)


def ground_truth_html(context: SceneContext) -> str:
    from semval.report import figures as fg

    files, out = context.files, context.out
    scoring = [t for run in files.runs if (t := _read(files.run_path(run, "scoring"))) is not None]
    if not scoring:
        return _note("this scene has no ground truth")
    scores = pd.concat(scoring, ignore_index=True)
    return "\n".join([_table_html(scoring_table(scores), "Per run and stage: GT-erroneous points, and each "
                                  "validator's precision and recall against them (n beside each)"),
                      _img(fg.save_png(fg.precision_recall_figure(scores, f"{files.scene}: validators"),
                                       out / "precision_recall.png"), "precision and recall")])


def variability_html(context: SceneContext) -> str:
    from semval.evaluation.compare import variability_matrices
    from semval.report import figures as fg

    files, out = context.files, context.out
    pairs = _read(files.path("pairs"))
    if pairs is None or not len(pairs):
        return _note("fewer than two runs to compare")
    errors, inliers, disagree = variability_matrices(pairs)
    return _img(fg.save_png(fg.variability_heatmap(errors, inliers, disagree, f"{files.scene}: run variability"),
                            out / "variability.png"), "run variability heatmap")


def matches_html(context: SceneContext) -> str:
    from semval.report import figures as fg
    from semval.sfm.database import database_match_matrix

    files, out = context.files, context.out
    database = files.path("database")
    if database is None:
        return _note("no database")
    matrix = database_match_matrix(database)
    return _img(fg.save_png(fg.match_matrix_figure(list(matrix.index), matrix.to_numpy(),
                                                   f"{files.scene}: verified matches"),
                            out / "matches.png"), "match matrix")


def gated_html(context: SceneContext) -> str:
    files, out = context.files, context.out
    gating_pairs = _read(files.path("gating_pairs"))
    if gating_pairs is None or not len(gating_pairs):
        return _note("no gated runs (runs.gating has no 'semantic')")
    return gating_html(files.scene, gating_pairs, _read(files.path("gating")), files.statistics, out)


def ranking_html(context: SceneContext) -> str:
    files = context.files
    if files.ranking is None or not len(files.ranking):
        return _note("no ranking")
    return _table_html(ranking_table(files.ranking), "Runs the verdict suspects of a fold rank last; "
                       "score = registered fraction x (1 - consistency violations) x (1 - occlusion "
                       "flags); scores within evaluation.score_tie_tolerance share a rank")


def surfaces_html(context: SceneContext) -> str:
    """The mesh table and the meshes seen from above (runs with a mesh.parquet)."""
    from semval.meshing.stage import MESHER_METHODS
    from semval.report import figures as fg
    from semval.report import surfaces as sf

    files, out = context.files, context.out
    tables = {run: t for run in files.runs if (t := _read(files.run_path(run, "mesh"))) is not None}
    if not tables:
        return _note("no meshes (meshing.enabled is off, or no run has a model)")
    scores = pd.concat(tables.values(), ignore_index=True)
    has_gt = scores["fscore"].notna().any()
    parts = [_table_html(sf.mesh_table(scores), "Per run and stage: each mesher's F-score, precision and recall "
                         "against the GT mesh (threshold: the GT camera threshold), median accuracy and "
                         "completeness (m), the share of the mesh the validated rays cross, and its area"
                         if has_gt else "Per run and stage: the share of each mesh the validated observation "
                         "rays cross (surface in space a camera saw through), and its area")]
    parts.append("<ul>" + "".join(f"<li><b>{name}</b>: {html.escape(text)}</li>" for name, text in MESHER_METHODS.items())
                 + "</ul>")
    surfaces, frames, in_gt = {}, {}, []
    for run in tables:
        transform, frames[run] = sf.view_frame(files.model(run), files.alignment(run), files.verdicts.get(run))
        surfaces[run] = sf.run_surfaces(partial(files.run_path, run), transform)
        in_gt.append(transform is not None)
    synthetic = files.path("synthetic")
    truth = sf.read_surface(synthetic / "mesh.ply") if has_gt and synthetic is not None else None
    figure = sf.surfaces_figure(surfaces, frames, scores, f"{files.scene}: meshes from above, coloured "
                                "by height", truth, "m, GT frame" if all(in_gt) else "model units")
    parts.append(_img(fg.save_png(figure, out / "surfaces.png", dpi=80), "meshes seen from above"))
    return "\n".join(parts)


@dataclass(frozen=True)
class Section:
    """One section of a scene: its anchor (``{scene}-{key}``), heading and body."""

    key: str
    title: str | Callable[[SceneContext], str]
    body: Callable[[SceneContext], str]

    def heading(self, context: SceneContext) -> str:
        return self.title(context) if callable(self.title) else self.title


# A scene's sections in the page's order; the verdict panel comes first, without a heading.
SECTIONS: tuple[Section, ...] = (
    Section("verdict", "", verdict_html),
    Section("top-down", lambda context: "Top-down views" + (" in the GT frame" if context.aligned else ""),
            top_down_html),
    Section("funnel", "What each validator removes", funnel_html),
    Section("segmentation", "Segmentation", segmentation_html),
    Section("ground-truth", "Ground truth: erroneous points and validators' precision / recall", ground_truth_html),
    Section("surfaces", "Surfaces: Poisson and Delaunay meshes of the raw and validated points", surfaces_html),
    Section("variability", "Run variability (each run aligned to each other run)", variability_html),
    Section("matches", "Match matrix", matches_html),
    Section("gating", "Semantic match gating: matches before and after, gated vs ungated runs", gated_html),
    Section("ranking", "Run ranking (no ground truth used)", ranking_html),
)


def _ratio_with_n(value, part, whole) -> str:
    return "-" if value is None or pd.isna(value) else f"{value:.2f} ({_format(part)} of {_format(whole)})"


def scoring_table(scores: pd.DataFrame) -> pd.DataFrame:
    """The scoring rows for a reader: counts beside fractions, precision and recall with their n
    (recall's n: the run's GT-erroneous raw points)."""
    raw = scores[scores.stage == "raw"].set_index("run").gt_erroneous_points
    return pd.DataFrame([{
        "run": r["run"], "stage": r["stage"],
        "GT-erroneous points": f"{_format(r.get('gt_erroneous_points'))} of {_format(r.get('gt_evaluable_points'))}",
        "precision": _ratio_with_n(r.get("precision"), r.get("true_positives"), r.get("flagged_points")),
        "recall": _ratio_with_n(r.get("recall"), r.get("true_positives"), raw.get(r["run"])),
        "GT-correct points removed": _format(r.get("gt_correct_removed_points")),
    } for r in scores.to_dict("records")])


def ranking_table(ranking: pd.DataFrame) -> pd.DataFrame:
    shared = ranking["rank"].value_counts()
    return pd.DataFrame({
        "rank": [f"{int(r)}" + (" (tie)" if shared[r] > 1 else "") for r in ranking["rank"]],
        "run": ranking.run,
        "suspected mis-registered images": ranking.suspected_misregistered_images.map(_format),
        "score": ranking.score.map(lambda v: f"{v:.3f}"),
        "registered": [f"{_format(a)} of {_format(b)}" for a, b in zip(ranking.registered_images, ranking.scene_images)],
        "consistency violations": ranking.violation_fraction.map(_percent),
        "occlusion flags": ranking.occluded_fraction.map(_percent),
        "any validator": ranking.flagged_fraction.map(_percent),
        "GT cameras off": ranking.gt_images_off.map(_format),
        "GT-best": ranking.gt_best.map(lambda b: "GT-best" if b else ""),
    })



def gating_comparison(statistics: pd.DataFrame) -> pd.DataFrame:
    """Per run of the ungated database (and its repaired run), its raw figures beside those of
    the same mapper and seed on the gated database, each cell "ungated / gated"."""
    raw = statistics[statistics.stage == "raw"].set_index("run")
    cols = [c for c in GATING_COMPARISON if c in raw.columns]
    rows = []
    for run in run_order(raw.index[raw.gating == "none"]):
        gated = gated_twin(run)
        rows.append({"run (ungated / gated)": run, **{
            f"{GATING_TITLES[c]}": f"{_format(raw.at[run, c])} / "
                                   f"{_format(raw.at[gated, c]) if gated in raw.index else '-'}" for c in cols}})
    return pd.DataFrame(rows)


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
        values = stats.iloc[0]
        parts.append(_table_html(pd.DataFrame({"statistic": values.index, "value": values.to_numpy()}),
                                 "Gating statistics"))
    if statistics is not None and "gating" in statistics.columns and statistics.gating.nunique() > 1:
        parts.append(_table_html(gating_comparison(statistics), "Gated vs ungated runs (raw models)"))
    return "\n".join(parts)


def build_report(inputs: dict, statistics: Path, provenance: Path, output: Path, figures: Path) -> Path:
    """Write the self-contained report and its PNG figures; return the report's path.

    ``inputs``: per scene, in the page's order, the files it reads (the report rule's
    manifest, semval.report.inputs.scene_inputs); nothing else is read but the statistics
    table and the provenance record.
    """
    from semval.report.provenance import provenance_html

    stats = _read(statistics)
    record = json.loads(Path(provenance).read_text())
    index = " | ".join(f"<a href='#scene-{html.escape(s)}'>{html.escape(s)}</a>" for s in inputs)
    body = [scene_section(scene_inputs, scene, stats, Path(figures), record) for scene, scene_inputs in inputs.items()]
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>semval report</title>"
            f"<style>{STYLE}</style></head><body><h1>semval report</h1>"
            f"<nav>scenes: {index} | <a href='statistics.html'>full statistics tables</a> | "
            "<a href='#provenance'>provenance</a></nav>\n"
            + "\n".join(body) + provenance_html(record)
            + "</body></html>")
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
