"""The provenance record: the project's commit, relative paths, mask folder digests, HTML."""

import hashlib
import shutil
import subprocess

import pytest

from semval.report import provenance as prov


def test_the_checkout_commit_is_recorded():
    record = prov.project_commit()
    head = subprocess.run(["git", "-C", str(prov.PACKAGE_CHECKOUT), "rev-parse", "HEAD"], capture_output=True,
                          text=True)
    if head.returncode:
        pytest.skip("the package does not run from a git checkout here")
    assert record["commit"] == head.stdout.strip() and isinstance(record["dirty"], bool)


def test_no_checkout_or_no_git_is_said_not_raised(tmp_path, monkeypatch):
    assert prov.project_commit(tmp_path) == {"commit": None, "note": "not a git checkout"}
    if shutil.which("git"):
        subprocess.run(["git", "init", "-q", str(tmp_path / "repo")], check=True)
        (tmp_path / "repo" / "inner").mkdir()
        # a package folder inside someone else's repository is not the project's checkout
        assert prov.project_commit(tmp_path / "repo" / "inner")["note"] == "not a git checkout"
        assert prov.project_commit(tmp_path / "repo") == {"commit": None, "note": "git checkout without a commit"}

    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(prov.subprocess, "run", no_git)
    assert prov.project_commit(tmp_path) == {"commit": None, "note": "git could not run (FileNotFoundError)"}


def test_paths_are_relative_never_absolute(tmp_path, monkeypatch):
    project = tmp_path / "main"
    (project / "results").mkdir(parents=True)
    monkeypatch.chdir(project)
    assert prov.display_path(project / "results" / "a.png") == "results/a.png"
    assert prov.display_path(tmp_path / "shared" / "models" / "m.onnx") == "../shared/models/m.onnx"
    elsewhere = prov.display_path("/opt/models/m.onnx", base=project)
    assert elsewhere == "m.onnx (outside the working directory)"


def _masks(folder, contents):
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in contents.items():
        (folder / name).write_bytes(data)
    return folder


def test_mask_folder_digest_is_what_coreutils_print(tmp_path):
    folder = _masks(tmp_path / "labels", {"b.png": b"2", "a.png": b"1", "notes.txt": b"x"})
    digest = prov.mask_folder_digest(folder)
    listing = "".join(f"{hashlib.sha256(data).hexdigest()}  {name}\n" for name, data in (("a.png", b"1"), ("b.png", b"2")))
    assert digest == {"files": 2, "sha256": hashlib.sha256(listing.encode()).hexdigest()}
    if shutil.which("sha256sum"):
        shell = subprocess.run(prov.MASK_DIGEST_COMMAND, shell=True, cwd=folder, capture_output=True, text=True)
        assert shell.stdout.split()[0] == digest["sha256"]
    _masks(folder, {"b.png": b"3"})
    assert prov.mask_folder_digest(folder)["sha256"] != digest["sha256"], "another mask, another sum"


def test_mask_scenes_get_a_relative_path_and_a_digest(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _masks(tmp_path / "masks", {"0001.png": b"m"})
    config = {"scenes": {"user": {"images": "x", "segmentation": {"masks": str(tmp_path / "masks")}},
                         "gone": {"images": "x", "segmentation": {"masks": str(tmp_path / "no_masks")}}}}
    models = prov.model_checksums(config)
    assert models["user"]["masks"] == "masks" and models["user"]["files"] == 1
    assert len(models["user"]["sha256"]) == 64 and "sha256sum" in models["user"]["sha256_of"]
    assert models["gone"]["error"] == "mask folder missing when provenance was recorded"


def test_a_missing_model_names_where_it_looked_without_absolute_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(prov.PACKAGE_CHECKOUT)
    config = {"scenes": {"a": {"images": "x", "segmentation": {"model": {"preset": "ade20k",
                                                                         "path": "resources/models/none.onnx"}}}}}
    error = prov.model_checksums(config)["a"]["error"]
    assert error == "model file not found (tried resources/models/none.onnx)"


def test_provenance_html_is_tables_not_preformatted_markdown():
    record = {"project": {"commit": "0123abc", "dirty": True}, "software": {"pycolmap": "4.2.1"},
              "platform": "Linux", "config": {"runs": {"seeds": [0, 1]}, "scenes": {"a<b": {"images": "x"}}},
              "models": {"sq": {"masks": "results/sq/labels", "files": 36, "sha256": "f" * 64},
                         "st": {"model": "cityscapes", "path": "../shared/models/c.onnx", "sha256": "e" * 64,
                                "verified": True}}}
    page = prov.provenance_html(record)
    assert "<pre>" not in page and page.count("<table") == 3
    assert "0123abc (with uncommitted changes)" in page
    assert "<td>mask folder, 36 PNG files</td><td>results/sq/labels</td><td>" + "f" * 64 in page
    assert "e" * 64 + " (as expected)" in page and "<td>runs.seeds</td><td>[0, 1]</td>" in page
    assert "scenes.a&lt;b.images" in page
    text = prov.provenance_markdown(record)
    assert "Project commit: 0123abc (with uncommitted changes)" in text
    assert "| sq | mask folder, 36 PNG files | results/sq/labels | " + "f" * 64 + " |" in text
    no_git = prov.provenance_html({"project": {"commit": None, "note": "not a git checkout"}})
    assert "Project commit: <code>not a git checkout</code>" in no_git
