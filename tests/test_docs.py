"""The README is the landing page: short, its links resolve (docs/ is checked by `make docs`,
MkDocs in strict mode), and every docs page is in the site's nav."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_is_a_landing_page_whose_links_resolve():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) < 250
    links = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text)
    assert links and not [link for link in links if not (ROOT / link).exists()]


def test_every_docs_page_is_in_the_nav():
    nav = yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"]
    listed = {page for entry in nav for page in entry.values()}
    assert listed == {path.name for path in (ROOT / "docs").glob("*.md")}


def test_the_rule_graph_section_is_fresh():
    from semval.rule_graph import PAGE, page_with, render, rule_graph_dot

    page = PAGE.read_text()
    assert page_with(render(rule_graph_dot()), page) == page, \
        "docs/architecture.md's rule graph is stale: run python -m semval.rule_graph"
