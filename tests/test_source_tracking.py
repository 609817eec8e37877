"""A changed source reruns what depends on it: the ingest of a scene depends on the names,
sizes and modification times of its images, so replacing, adding or removing one reruns it
(and, through its outputs, everything after it), and an untouched scene reruns nothing."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import cv2
import pytest
import yaml
from conftest import ROOT

SNAKEMAKE = [sys.executable, "-m", "snakemake", "-s", str(ROOT / "Snakefile")]

pytestmark = pytest.mark.slow


def _planned(workdir, config, *extra) -> dict[str, int]:
    """Jobs a dry run plans, by rule (from Snakemake's job stats table)."""
    out = subprocess.run([*SNAKEMAKE, "--directory", str(workdir), "--configfile", str(config), "--cores", "2",
                          "-n", *extra], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    jobs, table = {}, False
    for line in out.stdout.splitlines():
        if line.startswith("job ") and "count" in line:
            table = True
        elif table and line.strip() and not line.startswith("-"):
            name, count = line.split()[:2]
            if name == "total":
                break
            jobs[name] = int(count)
    return jobs


@pytest.fixture()
def ingested(tiny_scene, tmp_path):
    photos = tmp_path / "photos"
    shutil.copytree(tiny_scene / "images", photos)
    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump({"scenes": {"street": {"images": str(photos), "max_image_size": 320,
                                                            "segmentation": {"masks": str(tiny_scene / "labels"),
                                                                             "classes": "cityscapes"}}},
                                      "runs": {"seeds": [0], "mappers": ["incremental"], "repair": False}}))
    out = subprocess.run([*SNAKEMAKE, "--directory", str(tmp_path), "--configfile", str(config), "--cores", "2",
                          "--until", "ingest"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return tmp_path, config, photos


def test_an_untouched_scene_reruns_nothing_and_a_replaced_image_reruns_ingest(ingested):
    workdir, config, photos = ingested
    assert _planned(workdir, config, "--until", "ingest") == {}
    # replaced by other content with an older modification time (a copy that kept its mtime)
    first = sorted(photos.iterdir())[0]
    stat = first.stat()
    cv2.imwrite(str(first), cv2.flip(cv2.imread(str(first)), 1))
    os.utime(first, ns=(stat.st_atime_ns, stat.st_mtime_ns - 10**12))
    assert _planned(workdir, config, "--until", "ingest") == {"ingest": 1}
    after = _planned(workdir, config)
    assert after["ingest"] == 1 and after["features"] == 1 and after["reconstruct"] == 1


def test_an_added_or_removed_image_reruns_ingest(ingested):
    workdir, config, photos = ingested
    extra = photos / "zz_extra.jpg"
    shutil.copyfile(sorted(photos.iterdir())[0], extra)
    assert _planned(workdir, config, "--until", "ingest") == {"ingest": 1}
    extra.unlink()
    sorted(photos.iterdir())[-1].unlink()
    assert _planned(workdir, config, "--until", "ingest") == {"ingest": 1}
