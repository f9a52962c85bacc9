"""Sphinx configuration: ``make docs`` (``sphinx-build -W --keep-going docs docs/_build/html``)."""
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks/ for docs/gen_numbers.py; stepreg comes from the install

project = "stepreg"
author = "stepreg developers"
copyright = "2026, stepreg developers"
release = version = "0.1.0"

# MathJax is served from the build (sphinx-mathjax-offline ships it): the pages render their maths
# on a machine without the network, and load no script from elsewhere (tests/test_docs_build.py)
extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.mathjax", "sphinx-mathjax-offline",
              "myst_parser"]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "_generated"]  # the generated files are included by the pages
myst_enable_extensions = ["dollarmath"]
myst_heading_anchors = 4

autodoc_default_options = {"members": True, "member-order": "bysource"}
autodoc_typehints = "description"
autodoc_typehints_format = "short"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

html_theme = "furo"  # code blocks fit the text column (kornia's docs use it too)
html_static_path = ["_static"]
html_css_files = ["stepreg.css"]  # long code lines wrap in the column rather than scroll
suppress_warnings = ["myst.header"]  # pages moved from Markdown start below an H1 level at times

# The repository's Markdown records (BENCHMARKS.md, CLAIMS.md, the study reports) are included
# into pages as they are; their links to each other point at repository paths, which here
# are pages: map them (anchors dropped), in included files only.
_REPO_LINKS = {"benchmarks/results/CLAIMS.md": "/experiments.md#claims",
               "BENCHMARKS.md": "/benchmarks.md", "README.md": "/index.md"}


def _map_repo_links(app, relative_path, parent_docname, content):
    import re

    for target, page in _REPO_LINKS.items():
        content[0] = re.sub(r"\]\(" + re.escape(target) + r"(#[^)]*)?\)", "](" + page + ")", content[0])


def setup(app):
    app.connect("include-read", _map_repo_links)
autodoc_inherit_docstrings = False  # not torch.nn.Module.forward's generic text
