"""The docs render in a browser without network access: math is typeset, the landing table fits.

A tiny Sphinx project is built in a temporary folder with the kit's own math settings (the ones
``docs/conf.py`` uses, from ``docs/_math_config.py``), then opened in headless Chromium with every
host name unresolvable, so that a page that needed a CDN would show raw LaTeX. Skipped where
Chromium (Debian's ``chromium``) or Sphinx is not installed (all but the first test); .ci/run
installs both.
"""

from __future__ import annotations

import html
import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

DOCS_DIR = Path(__file__).resolve().parent.parent / "docs"
CHROMIUM = shutil.which("chromium")

_BROWSER_MARKS = (
    pytest.mark.skipif(CHROMIUM is None, reason="needs headless Chromium (apt-get install chromium)"),
    pytest.mark.skipif(importlib.util.find_spec("sphinx") is None, reason="needs the docs extra (Sphinx)"),
)


def _needs_browser(test):
    """Skip ``test`` where headless Chromium or Sphinx is missing."""
    for mark in _BROWSER_MARKS:
        test = mark(test)
    return test


PAGE = r"""
Math page
=========

Inline math: the model estimates :math:`\hat T(s, a, s')` and :math:`\hat R(s, a, s')`.

Display math:

.. math::

   Q(s, a) \leftarrow Q(s, a) + \alpha \bigl(r + \gamma \max_{a'} Q(s', a') - Q(s, a)\bigr)
"""


def _math_config():
    spec = importlib.util.spec_from_file_location("_docs_math_config", DOCS_DIR / "_math_config.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _build(src: Path, out: Path, conf: str, pages: dict[str, str], warnings_are_errors: bool = True):
    src.mkdir(parents=True)
    (src / "conf.py").write_text(conf, encoding="utf-8")
    for name, text in pages.items():
        (src / f"{name}.rst").write_text(text, encoding="utf-8")
    cmd = [sys.executable, "-m", "sphinx", "-q", "-b", "html", str(src), str(out)]
    if warnings_are_errors:
        cmd.insert(3, "-W")
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    return result


def _chromium(page: Path, tmp_path: Path, *args: str) -> str:
    """Open ``page`` in headless Chromium with no network (every host name fails to resolve)."""
    cmd = [
        CHROMIUM,
        "--headless",
        "--disable-gpu",
        "--no-sandbox",
        "--no-first-run",
        f"--user-data-dir={tmp_path / 'chromium-profile'}",
        "--host-resolver-rules=MAP * ~NOTFOUND",
        "--virtual-time-budget=10000",
        *args,
        page.as_uri(),
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout


def _visible_text(dom: str) -> str:
    """The text a reader sees: the DOM without scripts, styles and tags, entities decoded."""
    dom = re.sub(r"<(script|style)\b.*?</\1>", " ", dom, flags=re.DOTALL | re.IGNORECASE)
    return html.unescape(re.sub(r"<[^>]+>", " ", dom))


@pytest.fixture(scope="module")
def math_site(tmp_path_factory) -> Path:
    """A one-page site built with the kit's math settings; returns its output folder."""
    tmp = tmp_path_factory.mktemp("math_site")
    conf = (
        "import importlib.util\n"
        f"_spec = importlib.util.spec_from_file_location('_m', {str(DOCS_DIR / '_math_config.py')!r})\n"
        "_m = importlib.util.module_from_spec(_spec)\n"
        "_spec.loader.exec_module(_m)\n"
        "extensions = list(_m.MATH_EXTENSIONS)\n"
        "project = 'math-check'\n"
    )
    out = tmp / "html"
    _build(tmp / "src", out, conf, {"index": PAGE})
    return out


def test_math_settings_are_the_ones_conf_py_uses():
    conf_text = (DOCS_DIR / "conf.py").read_text(encoding="utf-8")
    assert "*MATH_EXTENSIONS" in conf_text
    assert '"sphinx.ext.mathjax"' not in conf_text  # only through _math_config.py
    assert "sphinx.ext.mathjax" in _math_config().MATH_EXTENSIONS


@_needs_browser
def test_built_page_loads_mathjax_from_the_site_itself(math_site):
    page = (math_site / "index.html").read_text(encoding="utf-8")
    scripts = re.findall(r"<script\b[^>]*\bsrc=\"([^\"]+)\"", page)
    mathjax = [s for s in scripts if "mathjax" in s.lower()]
    assert mathjax, f"no MathJax script on the page: {scripts}"
    remote = [s for s in scripts if re.match(r"(https?:)?//", s)]
    assert not remote, f"scripts loaded over the network: {remote}"
    config = _math_config()
    assert any(s.split("?")[0] == config.MATHJAX_SCRIPT for s in mathjax), mathjax
    assert (math_site / config.MATHJAX_SCRIPT).stat().st_size > 100_000
    # The fonts MathJax's CHTML output loads are shipped too.
    assert list((math_site / "_static" / "mathjax").rglob("MathJax_Main-Regular.woff"))
    # Before the browser runs MathJax the equations are raw LaTeX: that is what the next test removes.
    assert r"\(\hat T(s, a, s')\)" in html.unescape(page)


@_needs_browser
def test_math_renders_in_a_browser_without_network(math_site, tmp_path):
    page = math_site / "index.html"
    dom = _chromium(page, tmp_path, "--dump-dom")
    assert "Inline math" in dom, dom[:2000]
    containers = re.findall(r"<mjx-container\b[^>]*>", dom)
    assert len(containers) == 3, containers  # two inline equations, one display
    assert sum('display="true"' in c for c in containers) == 1, containers
    text = _visible_text(dom)
    for raw in (r"\(", r"\)", r"\[", r"\hat", r"\leftarrow"):
        assert raw not in text, f"raw LaTeX {raw!r} left in the rendered page"

    shot = tmp_path / "math.png"
    _chromium(page, tmp_path, f"--screenshot={shot}", "--window-size=1000,700")
    assert shot.exists() and shot.stat().st_size > 5_000
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# Measures, once the page has loaded, whether each table's scrolling wrapper (furo puts every table
# in one, and a table wider than the text column scrolls sideways inside it, its right columns
# hidden) has to scroll, and how far the table reaches to the right of the window; the result is
# written into the DOM so that ``--dump-dom`` carries it out.
_MEASURE_TABLES = """
<script>
window.addEventListener("load", () => {
  const article = document.querySelector("article") || document.body;
  const rows = [...article.querySelectorAll("table")].map((table) => {
    const box = table.parentElement;
    return {right: table.getBoundingClientRect().right, window: document.documentElement.clientWidth,
            scroll: box.scrollWidth, client: box.clientWidth, wrapper: box.className};
  });
  document.body.setAttribute("data-tables", JSON.stringify(rows));
});
</script>
"""


@_needs_browser
@pytest.mark.skipif(importlib.util.find_spec("furo") is None, reason="needs the furo theme (docs extra)")
def test_landing_page_table_fits_a_1400_pixel_window(tmp_path):
    """docs/index.rst built alone with the docs' theme: no table scrolls sideways at 1400 px.

    Only the landing page is built (in seconds), so its references to other pages stay unresolved;
    they render as the same code literals or words, which is what decides the width.
    """
    import json

    conf = "html_theme = 'furo'\nextensions = ['sphinx.ext.mathjax']\nproject = 'fit-check'\n"
    out = tmp_path / "html"
    index = (DOCS_DIR / "index.rst").read_text(encoding="utf-8")
    _build(tmp_path / "src", out, conf, {"index": index}, warnings_are_errors=False)
    page = out / "index.html"
    text = page.read_text(encoding="utf-8")
    assert "<table" in text
    measured = out / "index_measured.html"
    measured.write_text(text.replace("</body>", _MEASURE_TABLES + "</body>"), encoding="utf-8")

    dom = _chromium(measured, tmp_path, "--window-size=1400,1000", "--dump-dom")
    found = re.search(r'data-tables="([^"]*)"', dom)
    assert found, "the measuring script did not run"
    tables = json.loads(html.unescape(found.group(1)))
    assert tables, "no table measured"
    for table in tables:
        assert "table-wrapper" in table["wrapper"], table  # furo's wrapper: what the check is about
        assert table["scroll"] <= table["client"] + 1, f"table scrolls sideways: {table}"
        assert table["right"] <= table["window"], f"table reaches past the window: {table}"
