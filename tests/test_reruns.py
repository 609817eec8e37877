"""A changed setting reruns only what it feeds: every key of the config schema, changed after
a finished run, plans the rules its ``x-feeds`` names (the schema's table), what follows them,
and the provenance record with the two tables that embed it; nothing else."""

from __future__ import annotations

import copy
import multiprocessing
import re
import sys
from pathlib import Path

import pytest
import yaml
from conftest import ROOT, SCHEMA, run_snakemake

SEGMENTATION_SCHEMA = SCHEMA.parent / "segmentation.schema.yaml"
# What every change reruns: the provenance record of the resolved config (the aggregate and
# the report, which embed it, follow from the rule graph).
EVERY_CHANGE = {"provenance"}
# Rules planned beside a rerun one: the temporary inputs it needs made again.
TEMPORARY_INPUTS = {"features": {"extract_features"}}


def _schema_keys() -> list[tuple[tuple[str, ...], dict, list[str]]]:
    """Every leaf key of the schema (a scene's under ``scenes.*``), its node and the rules it feeds."""
    config = yaml.safe_load(SCHEMA.read_text())
    segmentation = yaml.safe_load(SEGMENTATION_SCHEMA.read_text())

    def resolve(node: dict) -> dict:
        ref = node.get("$ref")
        if ref is None:
            return node
        target = segmentation if ref.startswith("segmentation") else config["$defs"][ref.split("/")[-1]]
        return {**target, **{k: v for k, v in node.items() if k != "$ref"}}

    def walk(node: dict, path: tuple[str, ...], feeds: list[str] | None):
        node = resolve(node)
        feeds = node.get("x-feeds", feeds)
        if path == ("scenes",):
            yield from walk(node["additionalProperties"], ("scenes", "*"), feeds)
        elif node.get("type") == "object" and "properties" in node:
            for key, sub in node["properties"].items():
                yield from walk(sub, (*path, key), feeds)
        else:
            yield path, node, feeds

    return list(walk(config, (), None))


KEYS = _schema_keys()


def test_every_schema_key_says_what_it_feeds():
    missing = [".".join(path) for path, _, feeds in KEYS if feeds is None]
    assert not missing, f"keys without x-feeds (on them or their block): {missing}"


def _rule_graph(workdir: Path, config: dict, scratch: Path) -> dict[str, set[str]]:
    """Rule -> the rules that read its outputs, from ``snakemake --rulegraph`` (``all`` left out)."""
    path = scratch / f"graph-{abs(hash(repr(config)))}.yaml"
    path.write_text(yaml.safe_dump(config))
    out = run_snakemake(workdir, path, "--rulegraph").stdout
    names = dict(re.findall(r'^\s*(\d+)\[label = "(\w+)"', out, re.M))
    graph: dict[str, set[str]] = {name: set() for name in names.values()}
    for source, target in re.findall(r"^\s*(\d+) -> (\d+)", out, re.M):
        graph[names[source]].add(names[target])
    return {rule: readers - {"all"} for rule, readers in graph.items() if rule != "all"}


def _downstream(graph: dict[str, set[str]], rules, within: set[str] | None = None) -> set[str]:
    """``rules`` and every rule after them in ``graph``, only those ``within`` past the first
    (a scene's own rules: another scene may have rules it has not, as scoring without GT)."""
    within = set(graph) if within is None else within | set(rules)
    seen: set[str] = set()
    todo = [rule for rule in rules if rule in graph]
    while todo:
        rule = todo.pop()
        if rule not in seen:
            seen.add(rule)
            todo.extend(reader for reader in graph[rule] if reader in within)
    return seen | {extra for rule in seen for extra in TEMPORARY_INPUTS.get(rule, ())}


def _dry_run_argv(workdir: Path, config: dict, scratch: Path, *extra: str) -> list[str]:
    path = scratch / f"config-{abs(hash(repr(config)))}.yaml"
    path.write_text(yaml.safe_dump(config))
    return ["-s", str(ROOT / "Snakefile"), "--directory", str(workdir), "--configfile", str(path), "--cores", "2",
            "-n", "--quiet", "rules", *extra]


def _dry_run(argv: list[str]) -> tuple[int, str]:
    """`snakemake ARGV` in this (forked) process, its exit code and output: forked from a
    process that imported Snakemake once, a dry run costs a third of a fresh interpreter's."""
    import os
    import tempfile

    import snakemake.cli

    with tempfile.TemporaryFile(mode="w+") as out:
        os.dup2(out.fileno(), 1)
        os.dup2(out.fileno(), 2)
        # pytest's capture replaces sys.stdout and sys.stderr; Snakemake writes to those
        sys.stdout = sys.stderr = open(out.fileno(), "w", closefd=False)  # noqa: SIM115
        try:
            snakemake.cli.main(argv)
            code = 0
        except SystemExit as stop:
            code = stop.code or 0
        sys.stdout.flush()
        out.seek(0)
        return code, out.read()


def _planned_rules(output: str) -> set[str]:
    """The rules of a `-n --quiet rules` table (``all`` left out)."""
    rows = (line.split() for line in output.splitlines())
    return {row[0] for row in rows if len(row) == 2 and row[1].isdigit()} - {"all", "total", "job"}


def _changed(node: dict, value):
    """Another valid value of a plain key."""
    if "enum" in node:
        return next(option for option in node["enum"] if option != value)
    kinds = node.get("type")
    kind = next(k for k in kinds if k != "null") if isinstance(kinds, list) else kinds
    if kind == "boolean":
        return not value
    if kind == "integer":
        value = node.get("minimum", 1) if value is None else value
        return value - 1 if value + 1 > node.get("maximum", value + 1) else value + 1
    if kind == "number":
        return 2.0 if value is None else 0.8 * value if value else 0.1
    raise KeyError(kind)


def _noise_ground_truth(folder: Path) -> Path:
    """A COLMAP model naming the noise scene's images: a ground truth the config check accepts."""
    import numpy as np
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 100.0, 160, 120))
    for i in range(4):
        image = pycolmap.Image(name=f"n{i}.jpg", keypoints=np.zeros((0, 2)), camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([float(i), 0, 0])))
    folder.mkdir(parents=True, exist_ok=True)
    rec.write(folder)
    return folder


def _video(path: Path, frames: int = 6) -> Path:
    import cv2
    import numpy as np

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (160, 120))
    rng = np.random.default_rng(4)
    for _ in range(frames):
        writer.write(rng.integers(0, 255, (120, 160, 3), np.uint8))
    writer.release()
    return path


# The scene a scene key is changed on: the noise scene (an image folder) for the keys of a
# folder of photos, the tiny synthetic scene for the rest; a video scene's keys and sequential
# matching's `overlap` on a video scene mapped as far as its features.
FOLDER_KEYS = {"images", "on_corrupt", "single_camera", "ground_truth"}
VIDEO_KEYS = {"video", "fps", "max_frames", "overlap"}


@pytest.fixture(scope="module")
def video_features(tmp_path_factory):
    """A video scene, sequentially matched, run as far as its features."""
    workdir = tmp_path_factory.mktemp("video-features")
    config = {"scenes": {"clip": {"video": str(_video(workdir / "clip.avi")), "fps": 5.0,
                                  "matching": "sequential", "overlap": 2}},
              "runs": {"seeds": [0], "mappers": ["incremental"]}}
    path = workdir / "config.yaml"
    path.write_text(yaml.safe_dump(config))
    done = run_snakemake(workdir, path, "--until", "features")
    assert done.returncode == 0, done.stderr[-2000:]
    return workdir, config


def _scene_of(path: tuple[str, ...]) -> str:
    key = path[-1]
    return "clip" if key in VIDEO_KEYS else "noise" if key in FOLDER_KEYS else "tiny"


def _case(path: tuple[str, ...], node: dict, base: dict, run_dir: Path, workdir: Path) -> dict:
    """A copy of ``base`` (the config of the finished run in ``run_dir``) with the key at
    ``path`` (``scenes.*`` its scene's) changed; new files go to ``workdir``."""
    from semval.config import with_defaults

    config, filled = copy.deepcopy(base), with_defaults(base)
    if path[:2] == ("scenes", "*"):
        path = ("scenes", _scene_of(path), *path[2:])
    target, current = config, filled
    for part in path[:-1]:
        target, current = target.setdefault(part, {}), (current or {}).get(part)
    key, current = path[-1], (current or {}).get(path[-1])
    current = node.get("default") if current is None else current  # a block the fill leaves (segmentation)
    special = {
        ("images",): lambda: _copy_folder(Path(current), workdir / "noise_copy"),
        ("video",): lambda: str(_video(workdir / "other.avi", frames=5)),
        ("ground_truth",): lambda: str(_noise_ground_truth(workdir / "noise_gt")),
        ("camera_params",): lambda: "300,160,120,0",
        ("segmentation", "model"): lambda: "ade20k",
        ("segmentation", "scales"): lambda: [1.0, 0.75],
        ("segmentation", "masks"): lambda: str(_empty(workdir / "noise_masks")),
        # a synthetic scene imports its own labels as Cityscapes masks: named, so only the class names change
        ("segmentation", "classes"): lambda: target.update(masks=str(run_dir / "results/tiny/synthetic/labels")) or "ade20k",
        ("segmentation", "mapping"): lambda: {0: 0},
        ("segmentation", "groups"): lambda: {"dynamic": ["person"]},
        ("runs", "seeds"): lambda: [0, 1],
        ("runs", "mappers"): lambda: ["incremental"],
        ("runs", "gating"): lambda: ["none"],
        ("dense", "mode"): lambda: "never",  # `always` would plan the GPU rule where there is none
    }
    change = special.get(path[-2:]) or special.get(path[-1:])
    target[key] = change() if change else _changed(node, current)
    return config


def _copy_folder(source: Path, target: Path) -> str:
    import shutil

    if not target.exists():
        shutil.copytree(source, target)
    return str(target)


def _empty(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@pytest.mark.slow
def test_a_changed_key_reruns_what_it_feeds_and_nothing_else(tiny_workflow, video_features, tmp_path):
    """The per-key table of the configuration reference, checked: after a finished run each key
    in turn is changed and `snakemake -n` must plan exactly the rules it feeds, what follows
    them, and the provenance record's; a setting that leaves the outputs alone (a thread count,
    features.chunk_size) plans nothing else. A segmentation setting plans no ingest, features
    or mapping of ungated runs."""
    assert tiny_workflow.process.returncode == 0, tiny_workflow.process.stderr[-3000:]
    base = yaml.safe_load(tiny_workflow.config.read_text())
    # the rule graph of the whole workflow, and of each scene alone (the noise scene has no GT to score)
    graph = _rule_graph(tiny_workflow.workdir, base, tmp_path)
    scene_rules = {scene: set(_rule_graph(tiny_workflow.workdir, {**base, "scenes": {scene: config}}, tmp_path))
                   for scene, config in base["scenes"].items()}
    video_dir, video_base = video_features
    upstream_of_features = {"ingest", "extract_features", "features"}

    cases = []
    for path, node, feeds in KEYS:
        scene = _scene_of(path) if path[:2] == ("scenes", "*") else ""
        expected = _downstream(graph, [*feeds, *EVERY_CHANGE], scene_rules.get(scene))
        if path == ("runs", "seeds"):  # a seed added: its runs are mapped from scratch
            expected |= _downstream(graph, ["reconstruct"])
        if scene == "clip":
            argv = _dry_run_argv(video_dir, _case(path, node, video_base, video_dir, tmp_path), tmp_path,
                                 "--until", "features")
            expected &= upstream_of_features
        else:
            argv = _dry_run_argv(tiny_workflow.workdir, _case(path, node, base, tiny_workflow.workdir, tmp_path),
                                 tmp_path)
        cases.append((".".join(path), argv, expected))
    import snakemake.cli  # noqa: F401  (imported once, before the dry runs fork from this process)

    pool = multiprocessing.get_context("fork").Pool(2, maxtasksperchild=1)
    try:
        runs = pool.map_async(_dry_run, [argv for _, argv, _ in cases]).get(timeout=1800)
        pool.close()  # idle workers exit by themselves (a terminated one would print glog's trace)
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
    # a dry run that failed, or whose output did not reach us, plans nothing: say so
    failed = {key: output[-1500:] for (key, _, _), (code, output) in zip(cases, runs)
              if code or "Building DAG of jobs" not in output}
    assert not failed, failed
    results = [(key, _planned_rules(output), expected) for (key, _, expected), (_, output) in zip(cases, runs)]
    wrong = {key: {"planned but not fed": sorted(planned - expected), "fed but not planned": sorted(expected - planned)}
             for key, planned, expected in results if planned != expected}
    assert not wrong, wrong
    by_key = {key: planned for key, planned, _ in results}
    assert not {"ingest", "features", "extract_features"} & by_key["scenes.*.segmentation.strategy"]
    assert by_key["features.chunk_size"] == by_key["threads.mapping"] == {"provenance", "aggregate", "report"}
