"""How the docs render math: MathJax shipped with the docs, so equations render offline.

``docs/conf.py`` takes its math extensions from here, and ``tests/test_docs_render.py`` builds a
one-page project with the same settings and checks in a headless browser that the equations render
without network access. Keep this file free of heavy imports: the test loads it by path.

``sphinx.ext.mathjax`` writes each equation as ``\\(...\\)`` or ``\\[...\\]`` for MathJax to typeset in
the browser; by default it loads MathJax from a CDN, so without internet every equation stays raw
LaTeX. ``sphinx-mathjax-offline`` (the ``docs`` extra) copies MathJax 3 (its ``tex-chtml`` bundle, the
components it loads on demand and the fonts) into ``_static/mathjax/`` of the built docs and points
``mathjax_path`` there.
"""

from __future__ import annotations

# The extension that renders math, then the one that ships MathJax with the docs (it sets
# ``mathjax_path`` itself, to the local copy below).
MATH_EXTENSIONS: tuple[str, ...] = ("sphinx.ext.mathjax", "sphinx-mathjax-offline")

# Where the built docs load MathJax from, relative to the HTML output folder.
MATHJAX_SCRIPT = "_static/mathjax/tex-chtml.js"
