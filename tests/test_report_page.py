"""The workflow's report as a reader sees it: the tiny scene's index.html rendered in headless
Chromium (Debian's package, installed here when the tests run as root), and the page checks
themselves on pages made to fail them."""

import os
import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from semval.report.screenshot import find_chromium, page_facts, page_problems, screenshot


@pytest.fixture(scope="session")
def chromium():
    if find_chromium() is None and os.geteuid() == 0 and shutil.which("apt-get"):
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        install = ["apt-get", "install", "-y", "-qq", "chromium"]
        if subprocess.run(install, capture_output=True, env=env).returncode != 0:
            subprocess.run(["apt-get", "update", "-qq"], capture_output=True, env=env)
            subprocess.run(install, capture_output=True, env=env)
    if find_chromium() is None:
        pytest.skip("headless Chromium is missing and cannot be installed here (needs root and apt-get); "
                    "install Debian's chromium to run the page checks")
    return find_chromium()


def _page(tmp_path, body):
    path = tmp_path / "page.html"
    path.write_text(f"<!DOCTYPE html><html><head><meta charset='utf-8'></head><body style='margin:0'>{body}"
                    "</body></html>")
    return path


def test_the_tiny_scene_report_reads_right_in_a_1400x900_window(tiny_workflow, chromium, tmp_path):
    assert tiny_workflow.process.returncode == 0, tiny_workflow.process.stderr[-3000:]
    index = tiny_workflow.workdir / "results" / "report" / "index.html"
    facts = page_facts(index, 1400, 900)
    assert page_problems(facts) == []
    assert len(facts["images"]) >= 10 and all(i["natural_width"] > 0 for i in facts["images"])
    panels = {v["id"]: v["text"] for v in facts["verdicts"]}
    assert set(panels) == {"tiny-verdict", "noise-verdict"}
    assert "Verdict per run" in panels["tiny-verdict"] and "GT cameras within" in panels["tiny-verdict"]
    assert "consistent" in panels["tiny-verdict"] and "Ranked first without ground truth" in panels["tiny-verdict"]
    assert "failed" in panels["noise-verdict"]
    shot = screenshot(index, tmp_path / "front.png", 1400, 900)
    with Image.open(shot) as picture:
        assert picture.size == (1400, 900)
        assert np.asarray(picture.convert("L")).std() > 10  # something is drawn


def test_the_page_checks_find_broken_and_too_wide_images_and_a_missing_panel(chromium, tmp_path):
    wide = tmp_path / "wide.png"
    Image.fromarray(np.zeros((10, 3000), np.uint8)).save(wide)
    problems = page_problems(page_facts(_page(tmp_path, f"<img alt='wide' src='{wide.name}'>"
                                              "<img alt='gone' src='missing.png'>"), 1400, 900))
    assert "broken image: gone" in problems and "image wider than the window: wide" in problems
    assert "no verdict panel" in problems
    low = _page(tmp_path, "<div style='height:2000px'></div><div id='s-verdict'>late</div>")
    assert any("below the" in p for p in page_problems(page_facts(low, 1400, 900)))
