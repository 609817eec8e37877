"""What a reader sees of the report in a browser: a screenshot, and facts read off the rendered
page (image sizes, broken images, where each scene's verdict panel ends) by headless Chromium
(Debian's ``chromium``; no other browser is downloaded or needed).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
# Chromium's flags for a closed network and no desktop: no sandbox (root), no GPU, no
# background connections (the machine refuses them, many at a time).
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--virtual-time-budget=10000")
FACTS_ID = "semval-page-facts"
# Runs in the page once it has loaded and writes what it measured into an element of its own.
FACTS_SCRIPT = """<script>
window.addEventListener('load', () => {
  const box = e => { const r = e.getBoundingClientRect(); return {top: r.top + scrollY, bottom: r.bottom + scrollY,
                                                                  width: r.width}; };
  const facts = {
    viewport: {width: innerWidth, height: innerHeight},
    page_width: document.documentElement.scrollWidth,
    images: [...document.images].map(i => ({alt: i.alt, natural_width: i.naturalWidth, ...box(i)})),
    verdicts: [...document.querySelectorAll("[id$='-verdict']")].map(d => ({id: d.id, text: d.innerText,
                                                                          ...box(d)})),
  };
  const out = document.createElement('pre');
  out.id = 'FACTS_ID';
  out.textContent = JSON.stringify(facts);
  document.body.appendChild(out);
});
</script>""".replace("FACTS_ID", FACTS_ID)


class BrowserError(RuntimeError):
    """Chromium is missing or could not render the page."""


def find_chromium() -> str | None:
    return next((path for name in CHROMIUM_NAMES if (path := shutil.which(name))), None)


def _run(args: list[str], timeout: float) -> str:
    browser = find_chromium()
    if browser is None:
        raise BrowserError("no Chromium found; install it (Debian: apt-get install chromium)")
    with tempfile.TemporaryDirectory() as profile:
        out = subprocess.run([browser, *FLAGS, f"--user-data-dir={profile}", *args], capture_output=True,
                             text=True, timeout=timeout)
    if out.returncode != 0:
        raise BrowserError(f"chromium exited with {out.returncode}: {out.stderr.strip()[-500:]}")
    return out.stdout


def screenshot(page: Path, output: Path, width: int = 1400, height: int = 900, timeout: float = 120) -> Path:
    """A PNG of the top ``width`` x ``height`` of ``page`` as a window of that size shows it."""
    from semval.io import write_bytes

    with tempfile.TemporaryDirectory() as tmp:
        shot = Path(tmp) / "shot.png"
        _run([f"--window-size={width},{height}", f"--screenshot={shot}", Path(page).resolve().as_uri()], timeout)
        if not shot.exists():
            raise BrowserError(f"chromium wrote no screenshot of {page}")
        Path(output).parent.mkdir(parents=True, exist_ok=True)
        write_bytes(Path(output), shot.read_bytes())
    return Path(output)


def page_facts(page: Path, width: int = 1400, height: int = 900, timeout: float = 120) -> dict:
    """What the rendered page holds: the viewport, the page's width, every image's natural and
    shown width, and every verdict panel's text and vertical extent (px from the top)."""
    text = Path(page).read_text()
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / Path(page).name
        # the copy resolves relative links against the page's own folder
        base = f"<base href='{Path(page).resolve().parent.as_uri()}/'>"
        copy.write_text(text.replace("<head>", "<head>" + base, 1).replace("</body>", FACTS_SCRIPT + "</body>", 1))
        dom = _run([f"--window-size={width},{height}", "--dump-dom", copy.as_uri()], timeout)
    found = re.search(rf"<pre id=\"{FACTS_ID}\">(.*?)</pre>", dom, re.S)
    if found is None:
        raise BrowserError(f"the page {page} did not finish loading in chromium")
    import html

    return json.loads(html.unescape(found.group(1)))


def page_problems(facts: dict) -> list[str]:
    """What a reader would see wrong: a broken image, an image or the page wider than the window,
    no verdict panel, or the first verdict panel not fully visible without scrolling."""
    width, height = facts["viewport"]["width"], facts["viewport"]["height"]
    problems = [f"broken image: {i['alt']}" for i in facts["images"] if i["natural_width"] == 0]
    problems += [f"image wider than the window: {i['alt']}" for i in facts["images"] if i["width"] > width]
    if facts["page_width"] > width:
        problems.append(f"the page is {facts['page_width']} px wide in a {width} px window")
    if not facts["verdicts"]:
        problems.append("no verdict panel")
    elif facts["verdicts"][0]["bottom"] > height:
        problems.append(f"the first verdict panel ends at {facts['verdicts'][0]['bottom']:.0f} px, "
                        f"below the {height} px window")
    return problems


def small_screenshot(page: Path, output: Path, width: int, height: int, max_bytes: int) -> tuple[Path, int]:
    """A screenshot small enough to commit: palette colours, and narrower until it fits in
    ``max_bytes`` (the README's picture of the verdict panel and the first top-down view)."""
    import io

    from PIL import Image

    from semval.io import write_bytes

    with tempfile.TemporaryDirectory() as tmp, Image.open(screenshot(page, Path(tmp) / "shot.png", width, height)) as shot:
        picture = shot.convert("RGB")
    data = b""
    for scale in (1.0, 0.9, 0.8, 0.7, 0.6, 0.5):
        size = (round(picture.width * scale), round(picture.height * scale))
        small = picture.resize(size, Image.Resampling.LANCZOS).quantize(colors=96, dither=Image.Dither.NONE)
        buffer = io.BytesIO()
        small.save(buffer, format="PNG", optimize=True)
        data = buffer.getvalue()
        if len(data) <= max_bytes:
            break
    else:
        raise BrowserError(f"{output}: the screenshot stays above {max_bytes} bytes even at half size")
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    write_bytes(Path(output), data)
    print(f"{output}: {len(data) / 1000:.0f} kB", flush=True)
    return Path(output), len(data)
