"""What a rerun needs to check a result: software versions, model checksums and the config.

The ``provenance`` rule writes ``results/report/provenance.json`` (``semval provenance``);
``semval.report.tables.aggregate`` shows it at the end of statistics.md and statistics.html.
"""

from __future__ import annotations

import importlib.metadata
import json
import platform
from pathlib import Path

from semval.io import write_text

PACKAGES = ("pycolmap", "onnxruntime", "open3d", "snakemake", "numpy", "pandas", "opencv-python-headless")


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
    return {k: v for k, v in versions.items() if v is not None}


def model_checksums(config: dict, results: Path = Path("results")) -> dict:
    """Per scene: its label source, and for an ONNX model the file used and its sha256."""
    from semval.semantics import SegmentationConfig, SegmentationError, locate_model, model_entry_from_config
    from semval.semantics.chunks import scene_segmentation
    from semval.semantics.model_file import sha256_of

    out = {}
    for scene, scene_cfg in sorted(config.get("scenes", {}).items()):
        synthetic = Path(results) / scene / "synthetic" if "synthetic" in scene_cfg else None
        block = scene_segmentation(scene_cfg, synthetic)
        seg = SegmentationConfig.from_mapping(block)
        if seg.masks is not None:
            out[scene] = {"masks": str(seg.masks)}
            continue
        entry = model_entry_from_config(seg.model)
        record = {"model": entry.name, "file": entry.file, "expected_sha256": entry.sha256}
        try:
            path = locate_model(entry)
        except SegmentationError as err:
            record["error"] = str(err)
        else:
            record.update(path=str(path), sha256=sha256_of(path))
            record["verified"] = record["sha256"] == entry.sha256.lower()
        out[scene] = record
    return out


def provenance(config: dict, results: Path = Path("results")) -> dict:
    return {"software": software_versions(), "models": model_checksums(config, results),
            "config": config, "platform": platform.platform()}


def write_provenance(config: dict, output: Path, results: Path = Path("results")) -> dict:
    record = provenance(config, results)
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    write_text(Path(output), json.dumps(record, indent=2, sort_keys=True, default=str) + "\n")
    return record


def provenance_markdown(record: dict) -> str:
    lines = ["## Provenance", "", "| software | version |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in sorted(record.get("software", {}).items())]
    lines += ["", "| scene | label source | sha256 |", "|---|---|---|"]
    for scene, model in sorted(record.get("models", {}).items()):
        if "masks" in model:
            lines.append(f"| {scene} | masks {model['masks']} | |")
        else:
            sha = model.get("sha256") or model.get("error", "")
            lines.append(f"| {scene} | {model.get('model')} ({model.get('path', model.get('file'))}) | {sha} |")
    lines += ["", "Config:", "", "```json", json.dumps(record.get("config", {}), indent=2, sort_keys=True),
              "```", ""]
    return "\n".join(lines)
