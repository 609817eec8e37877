"""What a rerun needs to check a result: the project's commit, software versions, the checksums
of the label sources (model files and mask folders) and the config.

The ``provenance`` rule writes ``results/report/provenance.json`` (``semval provenance``);
``semval.report.tables.aggregate`` shows it at the end of statistics.md
(:func:`provenance_markdown`) and statistics.html (:func:`provenance_html`). Paths in the
record are relative (:func:`display_path`): a record compared between machines must not
differ by where the project happens to live.
"""

from __future__ import annotations

import hashlib
import html
import importlib.metadata
import json
import os
import platform
import subprocess
from pathlib import Path

from semval import BLAS_CORETYPE
from semval.io import write_text

PACKAGES = ("pycolmap", "onnxruntime", "open3d", "snakemake", "numpy", "pandas", "opencv-python-headless")

# The folder holding the ``semval`` package: a git checkout when the project is run from a clone.
PACKAGE_CHECKOUT = Path(__file__).resolve().parents[2]

# How a mask folder's sha256 is made, so a reader can recompute it with coreutils.
MASK_DIGEST_COMMAND = "LC_ALL=C sha256sum *.png | sha256sum"
MASK_DIGEST = f"the output of `{MASK_DIGEST_COMMAND}` run in the folder"


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def software_versions() -> dict:
    """Installed versions of the packages that decide results, and COLMAP's commit."""
    import pycolmap

    versions = {name: _version(name) for name in PACKAGES}
    versions["python"] = platform.python_version()
    versions["COLMAP_version"] = getattr(pycolmap, "COLMAP_version", None)
    versions["COLMAP_build"] = getattr(pycolmap, "COLMAP_build", None)
    # the linear-algebra kernels the mappers ran with (semval.pin_blas_kernels)
    versions["openblas_coretype"] = os.environ.get(BLAS_CORETYPE, "the CPU's own")
    return {k: v for k, v in versions.items() if v is not None}


def project_commit(checkout: Path = PACKAGE_CHECKOUT) -> dict:
    """The git commit of the checkout the package runs from and whether tracked files differ
    from it (``dirty``); ``commit`` None and a ``note`` saying why when there is none (not a
    git checkout, no git): provenance is recorded whatever the machine has."""
    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", str(checkout), *args], capture_output=True, text=True,
                              timeout=60, check=False)

    try:
        top = git("rev-parse", "--show-toplevel")
        if top.returncode:
            reason = top.stderr.strip().splitlines()[-1:] or ["git failed"]
            note = "not a git checkout" if "not a git repository" in top.stderr else reason[0]
            return {"commit": None, "note": note}
        if Path(top.stdout.strip()).resolve() != checkout.resolve():
            # e.g. an installed copy inside some other repository's folder
            return {"commit": None, "note": "not a git checkout"}
        head = git("rev-parse", "HEAD")
        if head.returncode:
            return {"commit": None, "note": "git checkout without a commit"}
        status = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError) as err:
        return {"commit": None, "note": f"git could not run ({type(err).__name__})"}
    return {"commit": head.stdout.strip(), "dirty": bool(status.stdout.strip())}


def display_path(path: Path | str, base: Path | None = None) -> str:
    """``path`` relative to ``base`` (the working directory) when inside it or in a folder
    beside it (``../shared/models/x.onnx``), else its name with a note: never a machine's
    absolute path."""
    # normalised, not resolved: a symlinked ../shared is still beside the project
    path, base = Path(os.path.abspath(path)), Path(os.path.abspath(base or Path.cwd()))
    for root, prefix in ((base, Path()), (base.parent, Path(".."))):
        if path.is_relative_to(root):
            return (prefix / path.relative_to(root)).as_posix()
    return f"{path.name} (outside the working directory)"


def mask_folder_digest(folder: Path) -> dict:
    """The mask files' count and one sha256 over their names and contents (:data:`MASK_DIGEST`),
    so a rerun with other masks shows as a different sum."""
    from semval.semantics.model_file import sha256_of

    files = sorted((p for p in folder.glob("*.png") if p.is_file() and not p.name.startswith(".")),
                   key=lambda p: p.name.encode())
    listing = "".join(f"{sha256_of(p)}  {p.name}\n" for p in files)
    return {"files": len(files), "sha256": hashlib.sha256(listing.encode()).hexdigest()}


def model_checksums(config: dict, results: Path = Path("results")) -> dict:
    """Per scene: its label source, the model file or mask folder used (relative path) and its
    sha256 (a model's checked against the expected one)."""
    from semval.semantics.config import SegmentationConfig, resolve_path, scene_segmentation
    from semval.semantics.errors import SegmentationError
    from semval.semantics.model_file import PROJECT_ROOT, locate_model, model_search_paths, sha256_of
    from semval.semantics.presets import model_entry_from_config

    out = {}
    for scene, scene_cfg in sorted(config.get("scenes", {}).items()):
        synthetic = Path(results) / scene / "synthetic" if "synthetic" in scene_cfg else None
        seg = SegmentationConfig.from_mapping(scene_segmentation(scene_cfg, synthetic))
        if seg.masks is not None:
            folder = resolve_path(seg.masks, Path.cwd())
            record = {"masks": display_path(folder)}
            if folder.is_dir():
                record.update(mask_folder_digest(folder), sha256_of=MASK_DIGEST)
            else:
                record["error"] = "mask folder missing when provenance was recorded"
            out[scene] = record
            continue
        entry = model_entry_from_config(seg.model)
        record = {"model": entry.name, "file": entry.file, "expected_sha256": entry.sha256}
        try:
            found = locate_model(entry)
        except SegmentationError:  # its message holds absolute paths
            tried = ", ".join(map(display_path, model_search_paths(entry, PROJECT_ROOT)))
            record["error"] = f"model file not found (tried {tried})"
        else:
            record.update(path=display_path(found), sha256=sha256_of(found))
            record["verified"] = record["sha256"] == entry.sha256.lower()
        out[scene] = record
    return out


def provenance(config: dict, results: Path = Path("results")) -> dict:
    return {"project": project_commit(), "software": software_versions(),
            "models": model_checksums(config, results), "config": config, "platform": platform.platform()}


def write_provenance(config: dict, output: Path, results: Path = Path("results")) -> dict:
    record = provenance(config, results)
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    write_text(Path(output), json.dumps(record, indent=2, sort_keys=True, default=str) + "\n")
    return record


def project_text(project: dict) -> str:
    """The project's commit in words: the sha, "(with uncommitted changes)" when dirty, or why
    there is none."""
    if not project.get("commit"):
        return project.get("note", "not recorded")
    return project["commit"] + (" (with uncommitted changes)" if project.get("dirty") else "")


def label_source_rows(models: dict) -> list[tuple[str, str, str, str]]:
    """(scene, label source, path, checksum or why there is none) per scene."""
    rows = []
    for scene, model in sorted(models.items()):
        if "masks" in model:
            files = f"mask folder, {model['files']:,} PNG files" if "files" in model else "mask folder"
            rows.append((scene, files, model["masks"], model.get("sha256") or model.get("error", "")))
            continue
        check = {True: " (as expected)", False: " (differs from the expected sum)"}.get(model.get("verified"), "")
        rows.append((scene, f"model {model.get('model')}", model.get("path", model.get("file", "")),
                     (model.get("sha256", "") + check) if "sha256" in model else model.get("error", "")))
    return rows


def config_rows(config: dict, prefix: str = "") -> list[tuple[str, str]]:
    """The config flattened to (dotted key, JSON value) rows, a table a reader can scan."""
    rows = []
    for key, value in sorted(config.items()):
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            rows += config_rows(value, f"{name}.")
        else:
            rows.append((name, json.dumps(value, sort_keys=True, default=str)))
    return rows


def provenance_markdown(record: dict) -> str:
    lines = ["## Provenance", "", f"Project commit: {project_text(record.get('project', {}))}", "",
             "| software | version |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in sorted(record.get("software", {}).items())]
    if "platform" in record:
        lines.append(f"| platform | {record['platform']} |")
    lines += ["", "| scene | label source | path | sha256 |", "|---|---|---|---|"]
    lines += ["| " + " | ".join(row) + " |" for row in label_source_rows(record.get("models", {}))]
    if any("files" in m for m in record.get("models", {}).values()):
        lines += ["", f"A mask folder's sha256 is what `{MASK_DIGEST_COMMAND}` prints when run in the folder."]
    lines += ["", "Config:", "", "```json", json.dumps(record.get("config", {}), indent=2, sort_keys=True),
              "```", ""]
    return "\n".join(lines)


def _html_table(caption: str, header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table class='provenance'><caption>{html.escape(caption)}</caption><tr>{head}</tr>{body}</table>"


def provenance_html(record: dict) -> str:
    """The record as an HTML fragment (a heading and tables) for statistics.html and index.html."""
    software = sorted(record.get("software", {}).items())
    if "platform" in record:
        software.append(("platform", record["platform"]))
    models = record.get("models", {})
    note = (f"<p>A mask folder's sha256 is what <code>{html.escape(MASK_DIGEST_COMMAND)}</code> prints "
            "when run in the folder.</p>" if any("files" in m for m in models.values()) else "")
    return "\n".join([
        "<section id='provenance'><h2>Provenance</h2>",
        f"<p>Project commit: <code>{html.escape(project_text(record.get('project', {})))}</code></p>",
        _html_table("Software", ("package", "version"), software),
        _html_table("Label sources", ("scene", "label source", "path", "sha256"), label_source_rows(models)),
        note,
        "<details><summary>Resolved config (defaults filled)</summary>",
        _html_table("Resolved config", ("key", "value"), config_rows(record.get("config", {}))),
        "</details></section>"])

